<!-- Walker-7 with its legs apart: walker_7_main.xml with the left leg 0.1
     to the +y side of the torso and the right leg 0.1 to the -y side (as
     Humanoid-2D-9's thighs are). Every degree of freedom is planar (slides
     along x and z, hinges about y) and the legs collide only with the floor,
     so the offset changes no dynamics; it changes only the legs' y position
     in their observation rows. In walker_7_main.xml the two legs' rows differ
     by the reset noise alone, and a weight-shared policy drives them alike.
     Not SMP's model: a probe (experiments/mujoco/probe-walker-symmetry.toml). -->
<mujoco model="walker_generic">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.002"/>
  <default>
    <joint armature="0.01" damping=".1" limited="true"/>
    <geom conaffinity="0" condim="3" contype="1" density="1000" friction=".7 .1 .1" rgba=".7 .5 .3 1"/>
  </default>
  <worldbody>
    <light cutoff="100" diffuse="1 1 1" dir="-1 0 -1.5" directional="true" exponent="1" pos="0 0 1.3" specular=".1 .1 .1"/>
    <geom conaffinity="1" condim="3" name="floor" pos="0 0 0" rgba=".2 .3 .4 1" size="40 40 40" type="plane"/>
    <body name="torso" pos="0 0 1.6">
      <camera mode="trackcom" name="track" pos="0 3 -0.6" xyaxes="1 0 0 0 0 -1"/>
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="rootx" pos="0 0 -1.6" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="rootz" pos="0 0 -1.6" ref="1.25" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="rooty" pos="0 0 -0.35" stiffness="0" type="hinge"/>
      <geom friction="0.9" fromto="0 0 0 0 0 -0.6" name="torso_geom" size="0.07" type="capsule"/>
      <body name="left1" pos="0 0.1 -0.6">
        <joint axis="0 -1 0" name="left1_joint" pos="0 0 0" range="-75 75" type="hinge"/>
        <geom friction="0.9" fromto="0 0 0 0 0 -0.48" name="left1_geom" size="0.056" type="capsule"/>
        <body name="left2" pos="0 0 -0.48">
          <joint axis="0 -1 0" name="left2_joint" pos="0 0 0" range="-75 75" type="hinge"/>
          <geom friction="0.9" fromto="0 0 0 0 0 -0.384" name="left2_geom" size="0.0448" type="capsule"/>
          <body name="left3" pos="0 0 -0.384">
            <joint axis="0 -1 0" name="left3_joint" pos="0 0 0" range="-75 75" type="hinge"/>
            <geom friction="0.9" fromto="0 0 0 0.2 0 0" name="left3_geom" size="0.06" type="capsule"/>
          </body>
        </body>
      </body>
      <body name="right1" pos="0 -0.1 -0.6">
        <joint axis="0 -1 0" name="right1_joint" pos="0 0 0" range="-75 75" type="hinge"/>
        <geom friction="0.9" fromto="0 0 0 0 0 -0.48" name="right1" size="0.056" type="capsule"/>
        <body name="right2" pos="0 0 -0.48">
          <joint axis="0 -1 0" name="right2_joint" pos="0 0 0" range="-75 75" type="hinge"/>
          <geom friction="0.9" fromto="0 0 0 0 0 -0.384" name="right2" size="0.0448" type="capsule"/>
          <body name="right3" pos="0 0 -0.384">
            <joint axis="0 -1 0" name="right3_joint" pos="0 0 0" range="-75 75" type="hinge"/>
            <geom friction="0.9" fromto="0 0 0 0.2 0 0" name="right3_geom" size="0.06" type="capsule"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="left1_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="left2_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="left3_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="right1_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="right2_joint"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="right3_joint"/>
  </actuator>
</mujoco>
