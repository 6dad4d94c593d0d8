//! Tests of the modular MuJoCo environments (`--features mujoco`; needs
//! `scripts/setup-mujoco.sh`).
#![cfg(feature = "mujoco")]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Instant;

use fgrl_sim::mujoco::mujoco_rs::prelude::{MjData, MjtObjBase};
use fgrl_sim::mujoco::{Agent, ModularMujocoEnv, MujocoConfig, LIMB_STATE_DIM, OBS_DIM};
use fgrl_sim::{ActionSpace, Env, SimError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// ---- allocation counting (per thread, so parallel tests do not interfere) ----

struct CountingAlloc;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the thread-local counter is a
// const-initialised Cell, which neither allocates nor needs a destructor.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn allocations() -> usize {
    ALLOCS.with(|c| c.get())
}

// ---- helpers ----

fn env(agent: Agent) -> ModularMujocoEnv {
    ModularMujocoEnv::new(&MujocoConfig::new(agent)).expect("model loads")
}

fn buffers(env: &ModularMujocoEnv) -> (Vec<f32>, Vec<f32>) {
    let spec = env.spec();
    (vec![0.0; spec.obs_len()], vec![0.0; spec.action_len()])
}

fn row(obs: &[f32], node: usize) -> &[f32] {
    &obs[node * OBS_DIM..(node + 1) * OBS_DIM]
}

fn joint_names(env: &ModularMujocoEnv) -> Vec<String> {
    let m = env.model();
    (0..m.ffi().njnt as usize)
        .map(|j| {
            m.id_to_name(MjtObjBase::mjOBJ_JOINT, j)
                .unwrap()
                .to_string()
        })
        .collect()
}

/// Names of the joints the actuators drive, in actuator order.
fn actuated_joints(env: &ModularMujocoEnv) -> Vec<String> {
    let m = env.model();
    let names = joint_names(env);
    m.actuator_trnid()
        .iter()
        .map(|t| names[t[0] as usize].clone())
        .collect()
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

struct Expected {
    bodies: &'static [&'static str],
    joints: &'static [&'static str],
    actuated: &'static [&'static str],
    gears: &'static [f64],
    edges: &'static [(usize, usize)],
    depth: &'static [f32],
    /// Hot index of each node's limb-type one-hot (None: all zeros).
    limb_types: &'static [Option<usize>],
    timestep: f64,
    rk4: bool,
    /// Total mass of the SMP model as MuJoCo 3.17 compiles the reference conversion.
    total_mass: f64,
}

fn expected(agent: Agent) -> Expected {
    match agent {
        Agent::Walker7 => Expected {
            bodies: &[
                "torso", "left1", "left2", "left3", "right1", "right2", "right3",
            ],
            joints: &[
                "rootx",
                "rootz",
                "rooty",
                "left1_joint",
                "left2_joint",
                "left3_joint",
                "right1_joint",
                "right2_joint",
                "right3_joint",
            ],
            actuated: &[
                "left1_joint",
                "left2_joint",
                "left3_joint",
                "right1_joint",
                "right2_joint",
                "right3_joint",
            ],
            gears: &[100.0; 6],
            edges: &[(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6)],
            depth: &[0.0, 1.0, 2.0, 3.0, 1.0, 2.0, 3.0],
            limb_types: &[
                Some(0),
                Some(1),
                Some(2),
                Some(3),
                Some(1),
                Some(2),
                Some(3),
            ],
            timestep: 0.002,
            rk4: true,
            total_mass: 33.531424,
        },
        Agent::Humanoid2d9 => Expected {
            bodies: &[
                "torso",
                "right_thigh",
                "right_shin",
                "left_thigh",
                "left_shin",
                "right_upper_arm",
                "right_lower_arm",
                "left_upper_arm",
                "left_lower_arm",
            ],
            joints: &[
                "abdomen_x",
                "abdomen_z",
                "abdomen_y",
                "right_hip_y",
                "right_knee",
                "left_hip_y",
                "left_knee",
                "right_shoulder1",
                "right_elbow",
                "left_shoulder1",
                "left_elbow",
            ],
            actuated: &[
                "right_hip_y",
                "right_knee",
                "left_hip_y",
                "left_knee",
                "right_shoulder1",
                "right_elbow",
                "left_shoulder1",
                "left_elbow",
            ],
            gears: &[150.0, 100.0, 150.0, 100.0, 12.5, 12.5, 12.5, 12.5],
            edges: &[
                (0, 1),
                (1, 2),
                (0, 3),
                (3, 4),
                (0, 5),
                (5, 6),
                (0, 7),
                (7, 8),
            ],
            depth: &[0.0, 1.0, 2.0, 1.0, 2.0, 1.0, 2.0, 1.0, 2.0],
            limb_types: &[None; 9],
            timestep: 0.002,
            rk4: true,
            total_mass: 42.11605,
        },
        Agent::Cheetah7 => Expected {
            bodies: &[
                "torso", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot",
            ],
            joints: &[
                "rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot",
            ],
            actuated: &["bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"],
            gears: &[120.0, 90.0, 60.0, 120.0, 60.0, 30.0],
            edges: &[(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6)],
            depth: &[0.0, 1.0, 2.0, 3.0, 1.0, 2.0, 3.0],
            limb_types: &[
                Some(0),
                Some(1),
                Some(2),
                Some(3),
                Some(1),
                Some(2),
                Some(3),
            ],
            timestep: 0.01,
            rk4: false,
            total_mass: 21.183717,
        },
        Agent::Hopper5 => Expected {
            bodies: &["torso", "thigh", "leg", "lower_leg", "foot"],
            joints: &[
                "rootx",
                "rootz",
                "rooty",
                "thigh_joint",
                "leg_joint",
                "lower_leg_joint",
                "foot_joint",
            ],
            actuated: &["thigh_joint", "leg_joint", "lower_leg_joint", "foot_joint"],
            gears: &[200.0; 4],
            edges: &[(0, 1), (1, 2), (2, 3), (3, 4)],
            depth: &[0.0, 1.0, 2.0, 3.0, 4.0],
            limb_types: &[Some(0), Some(1), Some(2), Some(2), Some(3)],
            timestep: 0.002,
            rk4: true,
            total_mass: 18.60137,
        },
        Agent::Hopper3 => Expected {
            bodies: &["torso", "thigh", "foot"],
            joints: &["rootx", "rootz", "rooty", "thigh_joint", "foot_joint"],
            actuated: &["thigh_joint", "foot_joint"],
            gears: &[200.0; 2],
            edges: &[(0, 1), (1, 2)],
            depth: &[0.0, 1.0, 2.0],
            limb_types: &[Some(0), Some(1), Some(3)],
            timestep: 0.002,
            rk4: true,
            total_mass: 13.038657,
        },
    }
}

// ---- model files and graph ----

#[test]
fn every_model_file_loads_with_smp_counts_and_names() {
    for agent in Agent::ALL {
        let env = env(agent);
        let want = expected(agent);
        let m = env.model();
        assert_eq!(
            m.ffi().nbody as usize,
            want.bodies.len() + 1,
            "{agent:?} nbody"
        );
        assert_eq!(m.id_to_name(MjtObjBase::mjOBJ_BODY, 0), Some("world"));
        assert_eq!(
            env.spec().graph.node_names,
            strings(want.bodies),
            "{agent:?}"
        );
        assert_eq!(joint_names(&env), strings(want.joints), "{agent:?} joints");
        assert_eq!(m.ffi().nu as usize, want.actuated.len(), "{agent:?} nu");
        assert_eq!(actuated_joints(&env), strings(want.actuated), "{agent:?}");
        let gears: Vec<f64> = m.actuator_gear().iter().map(|g| g[0]).collect();
        assert_eq!(gears, want.gears, "{agent:?} gears");
        assert!(
            m.actuator_ctrlrange().iter().all(|r| *r == [-1.0, 1.0]),
            "{agent:?}"
        );
        assert_eq!(m.ffi().opt.timestep, want.timestep, "{agent:?} timestep");
        assert_eq!(
            m.ffi().opt.integrator == 1,
            want.rk4,
            "{agent:?} integrator"
        );
        let mass: f64 = m.body_mass().iter().sum();
        assert!(
            (mass - want.total_mass).abs() < 1e-4,
            "{agent:?} mass {mass}"
        );
        // Actuators map to the nodes of their joints' bodies, never the torso.
        let nodes: Vec<usize> = (1..=want.actuated.len()).collect();
        assert_eq!(env.actuator_nodes(), nodes.as_slice(), "{agent:?}");
        assert!((env.dt() - 4.0 * want.timestep).abs() < 1e-15);
    }
}

#[test]
fn agent_graph_and_spec_follow_the_body_tree() {
    for agent in Agent::ALL {
        let env = env(agent);
        let want = expected(agent);
        let spec = env.spec();
        assert_eq!(spec.name, agent.name());
        assert_eq!(spec.graph.edges, want.edges, "{agent:?}");
        assert_eq!(spec.graph.feature_dim, 1);
        assert_eq!(spec.graph.node_features, want.depth, "{agent:?}");
        assert_eq!((spec.obs_dim, spec.state_dim), (20, 19));
        assert_eq!((OBS_DIM, LIMB_STATE_DIM), (20, 19));
        assert_eq!(spec.action_space, ActionSpace::Continuous { dim: 1 });
        assert_eq!(spec.max_steps, 1000);
        assert_eq!(spec.num_nodes(), want.bodies.len());
    }
}

#[test]
fn model_file_errors_and_config() {
    let mut config = MujocoConfig::new(Agent::Walker7);
    config.model_file = Some("no/such/walker.xml".into());
    match ModularMujocoEnv::new(&config) {
        Err(e @ SimError::Missing { .. }) => assert_eq!(
            e.to_string(),
            "MuJoCo model file no/such/walker.xml does not exist"
        ),
        other => panic!("expected Missing, got {:?}", other.err()),
    }

    let dir = std::env::temp_dir().join(format!("fgrl-mujoco-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.xml");
    std::fs::write(&bad, "<mujoco><worldbody><body></mujoco>").unwrap();
    config.model_file = Some(bad.clone());
    assert!(matches!(
        ModularMujocoEnv::new(&config),
        Err(SimError::ModelFormat { .. })
    ));
    // Loadable, but not SMP's layout (no root joints).
    std::fs::write(
        &bad,
        r#"<mujoco><worldbody><body name="torso"><geom size=".1"/></body></worldbody></mujoco>"#,
    )
    .unwrap();
    assert!(matches!(
        ModularMujocoEnv::new(&config),
        Err(SimError::ModelFormat { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();

    let mut config = MujocoConfig::new(Agent::Hopper3);
    config.frame_skip = 0;
    assert!(matches!(
        ModularMujocoEnv::new(&config),
        Err(SimError::BadParameter { .. })
    ));

    let parsed: MujocoConfig = serde_json::from_str(r#"{"agent": "hopper_5"}"#).unwrap();
    assert_eq!(parsed, MujocoConfig::new(Agent::Hopper5));
    let parsed: MujocoConfig =
        serde_json::from_str(r#"{"agent": "walker7", "frame_skip": 2, "max_steps": 10}"#).unwrap();
    assert_eq!(
        (parsed.agent, parsed.frame_skip, parsed.max_steps),
        (Agent::Walker7, 2, 10)
    );
    assert!(serde_json::from_str::<MujocoConfig>(r#"{"agent": "hopper_5", "seed": 1}"#).is_err());
    assert_eq!(
        serde_json::to_string(&MujocoConfig::new(Agent::Humanoid2d9)).unwrap(),
        r#"{"agent":"humanoid_2d_9_full","frame_skip":4,"max_steps":1000}"#
    );
}

// ---- observations ----

/// (qpos address, range in degrees) of each node's joint, from the model.
fn joint_of_node(env: &ModularMujocoEnv, node: usize) -> (usize, f64, f64) {
    let m = env.model();
    let j = m.body_jntadr()[node + 1] as usize;
    let r = m.jnt_range()[j];
    (
        m.jnt_qposadr()[j] as usize,
        r[0].to_degrees(),
        r[1].to_degrees(),
    )
}

#[test]
fn observation_layout() {
    for agent in Agent::ALL {
        let mut env = env(agent);
        let want = expected(agent);
        let (mut obs, _) = buffers(&env);
        env.reset(7, &mut obs);
        assert!(obs.iter().all(|v| v.is_finite()), "{agent:?}");
        let xpos = env.data().xpos().to_vec();
        for node in 0..env.spec().num_nodes() {
            let r = row(&obs, node);
            let b = node + 1;
            assert_eq!(
                r[0],
                (xpos[b][0] - xpos[1][0]) as f32,
                "{agent:?} x relative"
            );
            assert_eq!(r[1], xpos[b][1] as f32);
            assert_eq!(r[2], xpos[b][2] as f32);
            let mut one_hot = [0.0f32; 4];
            if let Some(t) = want.limb_types[node] {
                one_hot[t] = 1.0;
            }
            assert_eq!(&r[12..16], &one_hot, "{agent:?} limb type of node {node}");
            assert_eq!(r[19], want.depth[node], "{agent:?} distance feature");
            if node == 0 {
                assert_eq!(r[0], 0.0);
                assert_eq!(&r[16..19], &[0.0, 0.0, 0.0], "{agent:?} torso angle/range");
            } else {
                let (adr, lo, hi) = joint_of_node(&env, node);
                let q = env.qpos()[adr].to_degrees();
                assert!(
                    (r[16] as f64 - (q - lo) / (hi - lo)).abs() < 1e-6,
                    "{agent:?} node {node} angle"
                );
                if q >= lo && q <= hi {
                    assert!(
                        (0.0..=1.0).contains(&r[16]),
                        "{agent:?} node {node}: {}",
                        r[16]
                    );
                }
                assert_eq!(r[17], ((180.0 + lo) / 360.0) as f32);
                assert_eq!(r[18], ((180.0 + hi) / 360.0) as f32);
                assert!(r[17] < r[18]);
            }
        }
    }
}

#[test]
fn joint_angle_normalisation_and_relative_x_on_hand_set_states() {
    let mut env = env(Agent::Walker7);
    let (mut obs, _) = buffers(&env);
    let mut qpos = env.qpos().to_vec();
    let qvel = vec![0.0; env.qvel().len()];
    qpos[0] = 5.0; // torso x
    qpos[3] = (-75f64).to_radians(); // left1 at its lower limit
    qpos[4] = (75f64).to_radians(); // left2 at its upper limit
    qpos[5] = 0.0; // left3 mid-range
    qpos[6] = (37.5f64).to_radians();
    env.set_state(&qpos, &qvel);
    env.observe(&mut obs);
    assert_eq!(env.x_position(), 5.0);
    assert_eq!(row(&obs, 0)[0], 0.0);
    assert!(
        (row(&obs, 1)[0]).abs() < 1e-6,
        "left1 hangs below the torso"
    );
    assert!(row(&obs, 3)[0].abs() < 1.0, "x is relative, not absolute");
    let angles: Vec<f32> = (1..5).map(|n| row(&obs, n)[16]).collect();
    for (got, want) in angles.iter().zip([0.0, 1.0, 0.5, 0.75]) {
        assert!((got - want).abs() < 1e-6, "{angles:?}");
    }
    for n in 1..7 {
        assert_eq!(&row(&obs, n)[17..19], &[105.0 / 360.0, 255.0 / 360.0]);
    }
}

#[test]
fn orientation_is_the_exponential_map() {
    let mut env = env(Agent::Cheetah7);
    let (mut obs, _) = buffers(&env);
    let nv = env.qvel().len();
    for angle in [0.0, 0.3, -1.2, 2.5, -3.0] {
        let mut qpos = env.qpos().to_vec();
        qpos[2] = angle; // rooty
        qpos[3..].iter_mut().for_each(|q| *q = 0.0);
        env.set_state(&qpos, &vec![0.0; nv]);
        env.observe(&mut obs);
        for node in 0..7 {
            let e = &row(&obs, node)[9..12];
            // A pitch about +y by `angle`: every body has the torso's orientation.
            assert!(e[0].abs() < 1e-6 && e[2].abs() < 1e-6, "{e:?}");
            assert!((e[1] as f64 - angle).abs() < 1e-5, "{angle}: {e:?}");
        }
    }
    // Past π the map folds back: 4 rad about +y is 2π − 4 about −y.
    let mut qpos = env.qpos().to_vec();
    qpos[2] = 4.0;
    env.set_state(&qpos, &vec![0.0; nv]);
    env.observe(&mut obs);
    assert!((row(&obs, 0)[10] as f64 + (std::f64::consts::TAU - 4.0)).abs() < 1e-5);
}

#[test]
fn velocities_match_mujoco_object_velocity() {
    for agent in Agent::ALL {
        let mut env = env(agent);
        let (mut obs, _) = buffers(&env);
        env.reset(3, &mut obs);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let qpos = env.qpos().to_vec();
        let qvel: Vec<f64> = (0..env.qvel().len())
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        env.set_state(&qpos, &qvel); // mj_forward: kinematics and velocities agree
        env.observe(&mut obs);
        let data: &MjData<_> = env.data();
        for node in 0..env.spec().num_nodes() {
            // XBODY: the body frame (mjOBJ_BODY would be the inertial frame).
            let v = data.object_velocity(MjtObjBase::mjOBJ_XBODY, node + 1, false);
            let r = row(&obs, node);
            for k in 0..3 {
                assert!((r[6 + k] as f64 - v[k]).abs() < 1e-5, "{agent:?} angular");
                let lin = v[3 + k].clamp(-10.0, 10.0);
                assert!((r[3 + k] as f64 - lin).abs() < 1e-5, "{agent:?} linear");
            }
        }
        // Clipping at ±10.
        let mut fast = qvel.clone();
        fast[0] = 50.0;
        env.set_state(&qpos, &fast);
        env.observe(&mut obs);
        assert_eq!(row(&obs, 0)[3], 10.0, "{agent:?}");
    }
}

// ---- reward, actions, termination ----

#[test]
fn reward_formula_and_action_mapping() {
    for agent in Agent::ALL {
        let mut env = env(agent);
        let (mut obs, mut act) = buffers(&env);
        env.reset(1, &mut obs);
        let mut qvel = env.qvel().to_vec();
        qvel[0] = 1.5; // moving forward
        let qpos = env.qpos().to_vec();
        env.set_state(&qpos, &qvel);
        let n = env.spec().num_nodes();
        for (i, a) in act.iter_mut().enumerate() {
            *a = 0.1 * i as f32 - 0.3;
        }
        act[0] = 0.95; // the torso's output: ignored
        let x_before = env.x_position();
        let out = env.step(&act, &mut obs);
        let x_after = env.x_position();
        let ctrl_sq: f64 = act[1..].iter().map(|&a| f64::from(a).powi(2)).sum();
        let (alive, w) = match agent {
            Agent::Cheetah7 => (0.0, 0.1),
            _ => (1.0, 1e-3),
        };
        let want = (x_after - x_before) / env.dt() + alive - w * ctrl_sq;
        assert!(
            (f64::from(out.reward) - want).abs() < 1e-4,
            "{agent:?}: {} vs {want}",
            out.reward
        );
        assert!(x_after > x_before, "{agent:?} moved forward");
        let ctrl: Vec<f32> = env.data().ctrl().iter().map(|&c| c as f32).collect();
        assert_eq!(ctrl, act[1..n].to_vec(), "{agent:?} ctrl in actuator order");
    }
}

#[test]
fn the_torso_action_has_no_effect() {
    for agent in Agent::ALL {
        let mut a = env(agent);
        let (mut obs_a, mut act) = buffers(&a);
        a.reset(5, &mut obs_a);
        let mut b = a.clone();
        let mut obs_b = obs_a.clone();
        act.iter_mut().for_each(|x| *x = 0.4);
        let out_a = a.step(&act, &mut obs_a);
        act[0] = -1.0;
        let out_b = b.step(&act, &mut obs_b);
        assert_eq!(out_a, out_b, "{agent:?}");
        assert_eq!(obs_a, obs_b, "{agent:?}");
    }
}

/// Whether the edited reset state is terminal; also checks that a step
/// reports `terminated` exactly when its resulting state is terminal.
fn terminal_after(env: &mut ModularMujocoEnv, edit: impl Fn(&mut [f64], &mut [f64])) -> bool {
    let (mut obs, act) = buffers(env);
    env.reset(0, &mut obs);
    let mut qpos = env.qpos().to_vec();
    let mut qvel = env.qvel().to_vec();
    edit(&mut qpos, &mut qvel);
    env.set_state(&qpos, &qvel);
    let terminal = env.is_terminal();
    let out = env.step(&act, &mut obs);
    assert_eq!(out.terminated, env.is_terminal());
    assert!(!(out.terminated && out.truncated));
    terminal
}

#[test]
fn termination_on_hand_set_states() {
    let mut w = env(Agent::Walker7);
    assert!(!terminal_after(&mut w, |_, _| {}));
    assert!(terminal_after(&mut w, |q, _| q[1] = 2.3)); // too high
    assert!(terminal_after(&mut w, |q, _| q[2] = 1.2)); // tilted forward
    assert!(terminal_after(&mut w, |q, _| q[2] = -1.2));
    assert!(terminal_after(&mut w, |q, _| q[1] = 0.7)); // too low
    w.set_state(&[1.0, 1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[0.0; 9]);
    assert!(!w.is_terminal());

    let mut h = env(Agent::Humanoid2d9);
    assert!(!terminal_after(&mut h, |_, _| {}));
    assert!(terminal_after(&mut h, |q, _| q[1] = 2.3));
    assert!(terminal_after(&mut h, |q, _| q[1] = 0.3));
    assert!(terminal_after(&mut h, |q, _| q[2] = 1.1));

    for (agent, min_height) in [(Agent::Hopper5, 0.95), (Agent::Hopper3, 0.45)] {
        let mut e = env(agent);
        assert!(!terminal_after(&mut e, |_, _| {}), "{agent:?}");
        assert!(terminal_after(&mut e, |q, _| q[2] = 1.05), "{agent:?}");
        assert!(
            terminal_after(&mut e, |_, v| v[3] = 150.0),
            "{agent:?} |s[2:]| < 100"
        );
        // s = [qpos, qvel]: only s[0] (x) and s[1] (height) are unbounded.
        let (mut obs, _) = buffers(&e);
        e.reset(0, &mut obs);
        let mut qpos = e.qpos().to_vec();
        let qvel = vec![0.0; e.qvel().len()];
        qpos[0] = 150.0;
        e.set_state(&qpos, &qvel);
        assert!(!e.is_terminal(), "{agent:?}");
        qpos[0] = 0.0;
        // Not finite (checked without stepping: mj_step would warn and write MUJOCO_LOG.TXT).
        let mut nan = qvel.clone();
        nan[4] = f64::NAN;
        e.set_state(&qpos, &nan);
        assert!(e.is_terminal(), "{agent:?} finite");
        qpos[1] = min_height - 0.01;
        e.set_state(&qpos, &qvel);
        assert!(e.is_terminal(), "{agent:?} below {min_height}");
        qpos[1] = min_height + 0.01;
        e.set_state(&qpos, &qvel);
        assert!(!e.is_terminal(), "{agent:?} above {min_height}");
    }

    let mut c = env(Agent::Cheetah7);
    let mut qpos = c.qpos().to_vec();
    qpos[1] = -5.0;
    qpos[2] = 3.0;
    c.set_state(&qpos, &vec![1e3; c.qvel().len()]);
    assert!(!c.is_terminal(), "cheetah never terminates");
}

#[test]
fn cheetah_runs_to_truncation_and_limits_apply() {
    let mut env = env(Agent::Cheetah7);
    let (mut obs, mut act) = buffers(&env);
    env.reset(2, &mut obs);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for t in 1..=1000 {
        act.iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..1.0));
        let out = env.step(&act, &mut obs);
        assert!(!out.terminated);
        assert_eq!(out.truncated, t == 1000, "step {t}");
        assert_eq!(env.steps(), t);
    }
    assert_eq!(
        env.episode_stats(),
        fgrl_sim::EpisodeStats {
            success: None,
            nmi: None
        }
    );

    let mut config = MujocoConfig::new(Agent::Walker7);
    config.max_steps = 3;
    let mut env = ModularMujocoEnv::new(&config).unwrap();
    let (mut obs, act) = buffers(&env);
    env.reset(0, &mut obs);
    let outs: Vec<_> = (0..3).map(|_| env.step(&act, &mut obs)).collect();
    assert!(outs.iter().all(|o| !o.terminated));
    assert_eq!(
        outs.iter().map(|o| o.truncated).collect::<Vec<_>>(),
        [false, false, true]
    );
}

#[test]
#[should_panic(expected = "finished episode")]
fn stepping_a_finished_episode_panics() {
    let mut config = MujocoConfig::new(Agent::Hopper3);
    config.max_steps = 1;
    let mut env = ModularMujocoEnv::new(&config).unwrap();
    let (mut obs, act) = buffers(&env);
    env.reset(0, &mut obs);
    env.step(&act, &mut obs);
    env.step(&act, &mut obs);
}

// ---- reset and determinism ----

#[test]
fn reset_noise_ranges() {
    for agent in Agent::ALL {
        let mut env = env(agent);
        let (mut obs, _) = buffers(&env);
        let qpos0 = env.model().qpos0().to_vec();
        let (mut max_dq, mut max_dv) = (0.0f64, 0.0f64);
        for seed in 0..20 {
            env.reset(seed, &mut obs);
            let dq = env.qpos().iter().zip(&qpos0).map(|(q, q0)| (q - q0).abs());
            max_dq = dq.fold(max_dq, f64::max);
            max_dv = env.qvel().iter().fold(max_dv, |m, v| m.max(v.abs()));
            assert_eq!(env.steps(), 0);
            assert!(env.data().ctrl().iter().all(|&c| c == 0.0));
        }
        if agent == Agent::Cheetah7 {
            assert!(max_dq <= 0.1 && max_dq > 0.05, "{max_dq}");
            assert!(max_dv > 0.1 && max_dv < 1.0, "{max_dv}"); // 0.1·N(0,1) over 180 draws
        } else {
            assert!(max_dq <= 0.005 && max_dq > 0.004, "{agent:?} {max_dq}");
            assert!(max_dv <= 0.005 && max_dv > 0.004, "{agent:?} {max_dv}");
        }
    }
}

fn episode(env: &mut ModularMujocoEnv, seed: u64, steps: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut obs, mut act) = buffers(env);
    let mut trace = Vec::new();
    let mut rewards = Vec::new();
    env.reset(seed, &mut obs);
    trace.extend_from_slice(&obs);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xabcd);
    for _ in 0..steps {
        act.iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..1.0));
        let out = env.step(&act, &mut obs);
        trace.extend_from_slice(&obs);
        rewards.push(out.reward);
        if out.done() {
            break;
        }
    }
    (trace, rewards)
}

#[test]
fn same_seed_same_episode() {
    for agent in Agent::ALL {
        let mut a = env(agent);
        let mut b = a.clone();
        let first = episode(&mut a, 42, 200);
        assert_eq!(first, episode(&mut a, 42, 200), "{agent:?} same env twice");
        assert_eq!(first, episode(&mut b, 42, 200), "{agent:?} clone");
        assert_eq!(
            first,
            episode(&mut env(agent), 42, 200),
            "{agent:?} fresh env"
        );
        assert_ne!(first.0, episode(&mut a, 43, 200).0, "{agent:?} other seed");
    }
}

#[test]
fn clones_share_the_model_and_own_their_data() {
    let mut a = env(Agent::Walker7);
    let (mut obs, act) = buffers(&a);
    a.reset(0, &mut obs);
    let b = a.clone();
    assert!(std::ptr::eq(a.model(), b.model()));
    a.step(&act, &mut obs);
    assert_ne!(a.qpos(), b.qpos());
    assert_eq!(b.steps(), 0);
}

#[test]
fn no_heap_allocation_per_step() {
    for agent in Agent::ALL {
        let mut env = env(agent);
        let (mut obs, mut act) = buffers(&env);
        env.reset(9, &mut obs);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let before = allocations();
        for _ in 0..50 {
            act.iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..1.0));
            if env.step(&act, &mut obs).done() {
                env.reset(10, &mut obs);
            }
        }
        assert_eq!(allocations(), before, "{agent:?} allocated while stepping");
    }
}

/// Raw `mj_step` throughput against full environment steps on the same
/// trajectory (same controls, same reset states, frame_skip 4), one thread,
/// best of three alternating runs. Run by hand: `cargo test -p fgrl-sim
/// --features mujoco --release -- --ignored --nocapture throughput`.
#[test]
#[ignore = "timing; run by hand"]
fn throughput_raw_physics_vs_env() {
    const STEPS: usize = 10_000;
    for agent in Agent::ALL {
        let mut env = env(agent);
        let (mut obs, mut act) = buffers(&env);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let controls: Vec<f32> = (0..STEPS * act.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        // Untimed pass: where the episodes reset, and their first states.
        let mut resets = Vec::new();
        let mut done = true;
        for (t, c) in controls.chunks_exact(act.len()).enumerate() {
            if done {
                env.reset(t as u64, &mut obs);
                resets.push((t, env.qpos().to_vec(), env.qvel().to_vec()));
            }
            act.copy_from_slice(c);
            done = env.step(&act, &mut obs).done();
        }
        let nodes = env.actuator_nodes().to_vec();
        let mut data = env.data().clone();
        let (mut best_raw, mut best_env) = (f64::MAX, f64::MAX);
        for _ in 0..3 {
            let t0 = Instant::now();
            let mut next = resets.iter().peekable();
            for (t, c) in controls.chunks_exact(act.len()).enumerate() {
                if let Some((_, q, v)) = next.next_if(|r| r.0 == t) {
                    data.reset();
                    data.qpos_mut().copy_from_slice(q);
                    data.qvel_mut().copy_from_slice(v);
                    data.forward();
                }
                for (ctrl, &node) in data.ctrl_mut().iter_mut().zip(&nodes) {
                    *ctrl = f64::from(c[node]);
                }
                for _ in 0..4 {
                    data.step();
                }
            }
            best_raw = best_raw.min(t0.elapsed().as_secs_f64());

            let t0 = Instant::now();
            let mut next = resets.iter().peekable();
            for (t, c) in controls.chunks_exact(act.len()).enumerate() {
                if next.next_if(|r| r.0 == t).is_some() {
                    env.reset(t as u64, &mut obs);
                }
                act.copy_from_slice(c);
                env.step(&act, &mut obs);
            }
            best_env = best_env.min(t0.elapsed().as_secs_f64());
        }
        assert_eq!(env.qpos(), data.qpos(), "{agent:?}: same trajectory");
        // The observation alone, on the last state.
        let t0 = Instant::now();
        for _ in 0..STEPS {
            env.observe(&mut obs);
        }
        let observe = t0.elapsed().as_secs_f64();
        let (raw, full) = (STEPS as f64 / best_raw, STEPS as f64 / best_env);
        println!(
            "{:<20} raw {raw:>7.0} steps/s, env {full:>7.0} steps/s, env/raw {:.3}, \
             observe {:.2} us = {:.1}% of the raw step, {} episodes",
            agent.name(),
            full / raw,
            observe / STEPS as f64 * 1e6,
            100.0 * observe / best_raw,
            resets.len()
        );
        assert!(
            full / raw > 0.8,
            "{agent:?}: the environment costs too much"
        );
    }
}

/// The renderer's poses come from MuJoCo's kinematics: for a bent, shifted
/// `qpos`, every body origin equals the `xpos` of a full `mj_forward` of the
/// environment, and every geom sits on its body.
#[test]
fn kinematics_poses_equal_mujoco_forward() {
    use fgrl_sim::mujoco::kinematics::{GeomShape, Kinematics};
    for agent in [
        Agent::Walker7,
        Agent::Humanoid2d9,
        Agent::Cheetah7,
        Agent::Hopper5,
    ] {
        let mut e = env(agent);
        let cfg = MujocoConfig::new(agent);
        let mut k = Kinematics::from_file(&cfg.resolve_model_file().unwrap()).unwrap();
        assert_eq!(k.nq(), e.qpos().len());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let qpos: Vec<f64> = (0..k.nq())
            .map(|i| match i {
                0 => 3.25,
                1 => 0.4,
                _ => rng.random_range(-0.6..0.6),
            })
            .collect();
        let qvel = vec![0.0; e.qvel().len()];
        e.set_state(&qpos, &qvel);
        let pose = k.pose(&qpos);
        let xpos = e.data().xpos();
        assert_eq!(pose.body_pos.len(), xpos.len());
        for (b, (p, q)) in pose.body_pos.iter().zip(xpos).enumerate() {
            for c in 0..3 {
                assert!(
                    (p[c] - q[c]).abs() < 1e-12,
                    "{agent:?} body {b}: {p:?} vs {q:?}"
                );
            }
        }
        // The torso moved with qpos[0]: the pose is not the default one.
        assert!(
            (pose.body_pos[1][0] - 3.25).abs() < 0.5,
            "{:?}",
            pose.body_pos[1]
        );
        let geom_xpos = e.data().geom_xpos();
        for (g, (p, q)) in pose.geom_pos.iter().zip(geom_xpos).enumerate() {
            assert!(
                (0..3).all(|c| (p[c] - q[c]).abs() < 1e-12),
                "{agent:?} geom {g}"
            );
        }
        assert!(k
            .geoms()
            .iter()
            .any(|g| matches!(g.shape, GeomShape::Plane)));
        assert!(k.geoms().iter().filter(|g| g.body > 0).count() >= k.body_names().len() - 1);
        assert_eq!(k.body_names()[1], "torso");
    }
}

/// `velocity_scale` multiplies the linear and angular velocity columns and
/// nothing else; 1 (the default) leaves SMP's rows as they are.
#[test]
fn velocity_scale_scales_only_the_velocity_columns() {
    let mut plain = env(Agent::Walker7);
    let mut cfg = MujocoConfig::new(Agent::Walker7);
    cfg.velocity_scale = 0.1;
    let mut scaled = ModularMujocoEnv::new(&cfg).unwrap();
    let (mut a, actions) = buffers(&plain);
    let mut b = a.clone();
    plain.reset(5, &mut a);
    scaled.reset(5, &mut b);
    let act: Vec<f32> = (0..actions.len())
        .map(|i| if i % 2 == 0 { 0.7 } else { -0.4 })
        .collect();
    for _ in 0..20 {
        plain.step(&act, &mut a);
        scaled.step(&act, &mut b);
    }
    for node in 0..plain.spec().graph.num_nodes() {
        let (ra, rb) = (row(&a, node), row(&b, node));
        for c in 0..OBS_DIM {
            let want = if (3..9).contains(&c) {
                0.1 * ra[c]
            } else {
                ra[c]
            };
            assert!(
                (rb[c] - want).abs() <= 1e-6 * want.abs().max(1.0),
                "node {node} col {c}: {} vs {want}",
                rb[c]
            );
        }
    }
    assert!(
        a.iter().any(|v| v.abs() > 1.0),
        "some velocity exceeds 1 unscaled"
    );
    cfg.velocity_scale = 0.0;
    let e = ModularMujocoEnv::new(&cfg).unwrap_err().to_string();
    assert!(e.contains("velocity_scale"), "{e}");
}

/// `walker_7_split.xml` (the legs 0.1 either side in y) has the same
/// dynamics as `walker_7_main.xml`, step for step, and differs only in the
/// legs' y position column: it breaks the symmetry of the two legs'
/// observation rows and nothing else.
#[test]
fn the_split_walker_moves_as_the_main_one_and_differs_in_leg_y_only() {
    let mut main = env(Agent::Walker7);
    let mut cfg = MujocoConfig::new(Agent::Walker7);
    cfg.model_file = Some(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs/morphologies/walker_7_split.xml"),
    );
    let mut split = ModularMujocoEnv::new(&cfg).unwrap();
    let (a, b) = (episode(&mut main, 9, 300), episode(&mut split, 9, 300));
    assert_eq!(a.1, b.1, "rewards");
    assert!(a.1.len() > 50, "the episode ran ({} steps)", a.1.len());
    let nodes = main.spec().graph.num_nodes();
    let names = [
        "torso", "left1", "left2", "left3", "right1", "right2", "right3",
    ];
    assert_eq!(nodes, names.len());
    for (t, (fa, fb)) in
        a.0.chunks(nodes * OBS_DIM)
            .zip(b.0.chunks(nodes * OBS_DIM))
            .enumerate()
    {
        for (node, name) in names.iter().enumerate() {
            let (ra, rb) = (row(fa, node), row(fb, node));
            let dy = match name.chars().next() {
                Some('l') => 0.1,
                Some('r') => -0.1,
                _ => 0.0,
            };
            assert!(
                (rb[1] - ra[1] - dy).abs() < 1e-6,
                "step {t} {name} y: {} vs {}",
                rb[1],
                ra[1]
            );
            for c in (0..OBS_DIM).filter(|&c| c != 1) {
                assert_eq!(ra[c], rb[c], "step {t} {name} col {c}");
            }
        }
    }
}
