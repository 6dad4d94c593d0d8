<!-- Hopper-5 (SMP's hopper_5), written in local coordinates for MuJoCo 3.x.
     Same bodies, geoms, joints, actuators and options as the original
     (which used coordinate="global"); angles in degrees. Body frames sit
     where the original put them (not always at the joint). -->
<mujoco model="hopper">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.002"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="1" condim="1" contype="1" margin="0.001" rgba=".7 .5 .3 1" solimp=".8 .8 .01" solref=".02 1"/>
    <motor ctrllimited="true" ctrlrange="-.4 .4"/>
  </default>
  <worldbody>
    <light cutoff="100" diffuse="1 1 1" dir="-1 0 -1.5" directional="true" exponent="1" pos="0 0 1.3" specular=".1 .1 .1"/>
    <geom conaffinity="1" condim="3" name="floor" pos="0 0 0" rgba=".2 .3 .4 1" size="20 20 .125" type="plane"/>
    <body name="torso" pos="0 0 1.75">
      <camera mode="trackcom" name="track" pos="0 3 -0.75" xyaxes="1 0 0 0 0 -1"/>
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="rootx" pos="0 0 -1.75" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="rootz" pos="0 0 -1.75" ref="1.75" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="rooty" pos="0 0 0" stiffness="0" type="hinge"/>
      <geom friction="0.9" fromto="0 0 0.2 0 0 -0.2" name="torso_geom" size="0.05" type="capsule"/>
      <body name="thigh" pos="0 0 -0.2">
        <joint axis="0 -1 0" name="thigh_joint" pos="0 0 0" range="-150 0" type="hinge"/>
        <geom friction="0.9" fromto="0 0 0 0 0 -0.45" name="thigh_geom" size="0.05" type="capsule"/>
        <body name="leg" pos="0 0 -0.7">
          <joint axis="0 -1 0" name="leg_joint" pos="0 0 0.25" range="-150 0" type="hinge"/>
          <geom friction="0.9" fromto="0 0 0.25 0 0 -0.25" name="leg_geom" size="0.04" type="capsule"/>
          <body name="lower_leg" pos="0 0 -0.5">
            <joint axis="0 -1 0" name="lower_leg_joint" pos="0 0 0.25" range="-150 0" type="hinge"/>
            <geom friction="0.9" fromto="0 0 0.25 0 0 -0.25" name="lower_leg_geom" size="0.04" type="capsule"/>
            <body name="foot" pos="0.065 0 -0.25">
              <joint axis="0 -1 0" name="foot_joint" pos="-0.065 0 0" range="-45 45" type="hinge"/>
              <geom friction="2.0" fromto="-0.195 0 0 0.195 0 0" name="foot_geom" size="0.06" type="capsule"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="thigh_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="leg_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="lower_leg_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="foot_joint"/>
  </actuator>
</mujoco>
