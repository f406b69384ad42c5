//! Hopper-v5 episode rules: observation, reward terms, termination, truncation, reset noise,
//! actions, and the per-node layout.

use std::path::Path;
use strider_sim::env::{ActionCheck, ActionError, EndReason, Env, EnvConfig};
use strider_sim::ground::GroundDesc;
use strider_sim::mjcf;
use strider_sim::robot::RobotDesc;

fn hopper() -> RobotDesc {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mjcf/hopper.xml");
    mjcf::import_file(&p).expect("hopper.xml").robot
}

fn env(config: EnvConfig) -> Env {
    Env::new(&hopper(), &GroundDesc::mujoco_default(), config, 3)
}

#[test]
fn observation_is_qpos_without_x_then_clipped_qvel() {
    let mut e = env(EnvConfig::default());
    let qpos = [0.3, 1.2, 0.01, -0.1, -0.2, 0.05];
    let qvel = [1.0, -2.0, 30.0, -40.0, 0.5, 0.25];
    let obs = e.reset_to(&qpos, &qvel);
    assert_eq!(obs.len(), 11);
    for k in 0..5 {
        assert!((obs[k] - qpos[k + 1]).abs() < 1e-6, "obs {k}");
    }
    let clipped = [1.0, -2.0, 10.0, -10.0, 0.5, 0.25];
    for k in 0..6 {
        assert!(
            (obs[5 + k] - clipped[k]).abs() < 1e-5,
            "obs {}: {}",
            5 + k,
            obs[5 + k]
        );
    }
}

#[test]
fn reward_is_forward_velocity_plus_healthy_minus_control_cost() {
    let mut e = env(EnvConfig::default());
    e.reset();
    let a = [0.3, -0.4, 0.5];
    let x0 = e.state().qpos[0];
    let info = e.step(&a).expect("step");
    let xv = (e.state().qpos[0] - x0) / 0.008;
    assert!((info.x_velocity - xv).abs() < 1e-9);
    assert!((info.reward_forward - xv).abs() < 1e-9);
    assert!((info.reward_ctrl + 1e-3 * (0.09 + 0.16 + 0.25)).abs() < 1e-12);
    assert_eq!(info.reward_survive, 1.0);
    let total = info.reward_forward + info.reward_ctrl + info.reward_survive;
    assert!((info.reward - total).abs() < 1e-12);
    assert!(!info.terminated && !info.truncated && info.end.is_none());
}

#[test]
fn terminates_when_too_low_tipped_or_out_of_range_and_pays_no_healthy_reward() {
    // The health rule itself, on states set directly.
    let mut e = env(EnvConfig::default());
    e.reset_to(&[0.0, 0.69, 0.0, 0.0, 0.0, 0.0], &[0.0; 6]);
    assert!(!e.is_healthy(), "z ≤ 0.7");
    e.reset_to(&[0.0, 0.71, 0.0, 0.0, 0.0, 0.0], &[0.0; 6]);
    assert!(e.is_healthy());
    e.reset_to(&[0.0, 1.25, -0.2, 0.0, 0.0, 0.0], &[0.0; 6]);
    assert!(!e.is_healthy(), "|pitch| ≥ 0.2");
    e.reset_to(
        &[0.0, 1.25, 0.0, 0.0, 0.0, 0.0],
        &[0.0, 0.0, 0.0, 0.0, 100.0, 0.0],
    );
    assert!(!e.is_healthy(), "|qvel| ≥ 100");
    // And through a step.
    let cases: [([f64; 6], [f64; 6]); 2] = [
        ([0.0, 1.25, 0.25, 0.0, 0.0, 0.0], [0.0; 6]),
        (
            [0.0, 1.25, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 150.0],
        ),
    ];
    for (qpos, qvel) in cases {
        let mut e = env(EnvConfig::default());
        e.reset_to(&qpos, &qvel);
        let info = e.step(&[0.0; 3]).expect("step");
        assert!(info.terminated, "{qpos:?} {qvel:?}");
        assert_eq!(info.end, Some(EndReason::Unhealthy));
        assert_eq!(info.reward_survive, 0.0);
        assert!(!info.truncated);
    }
}

#[test]
fn time_limit_truncates_without_terminating() {
    let mut e = env(EnvConfig {
        max_episode_steps: 3,
        ..EnvConfig::default()
    });
    e.reset();
    for t in 0..3 {
        let info = e.step(&[0.0; 3]).expect("step");
        assert!(!info.terminated);
        assert_eq!(info.truncated, t == 2);
    }
    assert_eq!(e.steps(), 3);
}

#[test]
fn reset_noise_is_uniform_within_the_scale_and_seeded() {
    let mut a = env(EnvConfig::default());
    let mut b = env(EnvConfig::default());
    for _ in 0..20 {
        let (oa, ob) = (a.reset(), b.reset());
        assert_eq!(oa, ob, "same seed, same resets");
        let s = a.state();
        assert!((s.qpos[1] - 1.25).abs() <= 5e-3 + 1e-6);
        assert!(s.qpos[2..].iter().all(|q| q.abs() <= 5e-3 + 1e-6));
        assert!(s.qvel.iter().all(|v| v.abs() <= 5e-3 + 1e-6));
    }
    let mut c = Env::new(
        &hopper(),
        &GroundDesc::mujoco_default(),
        EnvConfig::default(),
        4,
    );
    assert_ne!(c.reset(), a.reset(), "another seed, another reset");
}

#[test]
fn out_of_range_actions_are_clamped_and_flagged_non_finite_rejected() {
    let mut e = env(EnvConfig::default());
    e.reset();
    let before = e.state().clone();
    assert!(matches!(
        e.step(&[0.0, f64::NAN, 0.0]),
        Err(ActionError::NonFinite { index: 1, .. })
    ));
    assert!(matches!(
        e.step(&[0.0, f64::INFINITY, 0.0]),
        Err(ActionError::NonFinite { index: 1, .. })
    ));
    assert!(matches!(
        e.step(&[0.0; 2]),
        Err(ActionError::WrongLength { got: 2, want: 3 })
    ));
    assert_eq!(
        e.state(),
        &before,
        "a rejected action leaves the world untouched"
    );
    assert_eq!(e.steps(), 0);
    let info = e.step(&[2.0, -3.0, 0.5]).expect("clamped");
    assert_eq!(info.action, ActionCheck::Clamped);
    let mut twin = env(EnvConfig::default());
    twin.reset();
    let clean = twin.step(&[1.0, -1.0, 0.5]).expect("in range");
    assert_eq!(clean.action, ActionCheck::Ok);
    assert_eq!(
        e.state(),
        twin.state(),
        "clamping equals the clamped action"
    );
}

#[test]
fn a_physics_blow_up_ends_the_episode_without_panicking() {
    let mut robot = hopper();
    for b in &mut robot.bodies {
        if let Some(j) = &mut b.joint {
            j.gear = 3e38;
        }
    }
    let mut e = Env::new(
        &robot,
        &GroundDesc::mujoco_default(),
        EnvConfig::default(),
        0,
    );
    e.reset();
    let mut ended = None;
    for _ in 0..50 {
        let info = e.step(&[1.0, -1.0, 1.0]).expect("step");
        if info.end.is_some() {
            ended = info.end;
            break;
        }
    }
    assert!(ended == Some(EndReason::PhysicsBlowUp), "{ended:?}");
    // The world keeps working after a reset.
    e.reset();
    assert!(e.observation().iter().all(|v| v.is_finite()));
}

#[test]
fn node_observation_follows_the_runtime_layout() {
    let mut e = env(EnvConfig::default());
    e.reset();
    e.step(&[0.1, 0.2, 0.3]).expect("step");
    let flat = e.observation();
    let nodes = e.node_observation();
    let graph = hopper().graph();
    assert_eq!(nodes.len(), 4);
    assert_eq!(graph.edges, vec![(0, 1), (1, 2), (2, 3)]);
    for (n, slots) in graph.slots.iter().enumerate() {
        for (s, idx) in slots.iter().enumerate() {
            let want = idx.map(|i| flat[i]).unwrap_or(0.0);
            assert_eq!(nodes[n][s], want, "node {n} slot {s}");
        }
    }
    // Torso: z, pitch, vx, vz, pitch rate; hinge k: angle, angular velocity.
    assert_eq!(nodes[0][0], flat[0]);
    assert_eq!(nodes[0][2], flat[5]);
    assert_eq!(nodes[2], [flat[3], flat[9], 0.0, 0.0, 0.0]);
}

fn shipped(model: &str) -> RobotDesc {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("data/mjcf/{model}.xml"));
    mjcf::import_file(&p).expect("model").robot
}

#[test]
fn each_shipped_model_follows_its_skeletons_rules() {
    use strider_sim::robot::Skeleton;
    assert_eq!(hopper().skeleton, Skeleton::Hopper);
    assert_eq!(EnvConfig::of(&hopper()), EnvConfig::default());
    let walker = shipped("walker2d_v5");
    assert_eq!(walker.skeleton, Skeleton::Walker2d);
    let w = EnvConfig::of(&walker);
    assert_eq!(
        (w.healthy_z_range, w.healthy_angle_range),
        ((0.8, 2.0), (-1.0, 1.0))
    );
    let cheetah = shipped("half_cheetah");
    assert_eq!(cheetah.skeleton, Skeleton::HalfCheetah);
    let c = EnvConfig::of(&cheetah);
    assert!(!c.terminate_when_unhealthy && c.healthy_reward == 0.0);
    assert_eq!((c.ctrl_cost_weight, c.frame_skip), (0.1, 5));
    // MuJoCo's options of the three files: 2 ms RK4, and HalfCheetah's 10 ms Euler.
    use strider_sim::world::{Integrator, PHYSICS_DT};
    assert_eq!(hopper().skeleton.physics(), (PHYSICS_DT, Integrator::Rk4));
    assert_eq!(walker.skeleton.physics(), (PHYSICS_DT, Integrator::Rk4));
    assert_eq!(cheetah.skeleton.physics(), (0.01, Integrator::Euler));
}

#[test]
fn walker2d_terminates_on_its_height_and_pitch_not_on_the_state_range() {
    let walker = shipped("walker2d_v5");
    let mut e = Env::new(
        &walker,
        &GroundDesc::mujoco_default(),
        EnvConfig::of(&walker),
        1,
    );
    let mut qpos = e.init_qpos().to_vec();
    let zero = vec![0.0; qpos.len()];
    // A pitch of 0.5 would end a Hopper's episode; a Walker2d's is healthy up to 1.
    qpos[2] = 0.5;
    e.reset_to(&qpos, &zero);
    assert!(e.is_healthy());
    qpos[2] = 1.0;
    e.reset_to(&qpos, &zero);
    assert!(!e.is_healthy());
    qpos[2] = 0.0;
    qpos[1] = 2.0;
    e.reset_to(&qpos, &zero);
    assert!(!e.is_healthy(), "too high");
    qpos[1] = e.init_qpos()[1];
    let mut fast = zero.clone();
    fast[4] = 150.0;
    e.reset_to(&qpos, &fast);
    assert!(e.is_healthy(), "no state-range rule");
}

#[test]
fn half_cheetah_reset_noise_is_uniform_on_qpos_and_normal_on_qvel() {
    let cheetah = shipped("half_cheetah");
    let mut e = Env::new(
        &cheetah,
        &GroundDesc::mujoco_default(),
        EnvConfig::of(&cheetah),
        4,
    );
    let init = e.init_qpos().to_vec();
    let (mut qpos_max, mut qvel) = (0.0f64, Vec::new());
    for _ in 0..300 {
        e.reset();
        let s = e.state();
        for (q, q0) in s.qpos.iter().zip(&init) {
            qpos_max = qpos_max.max((q - q0).abs());
        }
        qvel.extend_from_slice(&s.qvel);
    }
    assert!(
        qpos_max <= 0.1 && qpos_max > 0.09,
        "uniform ±0.1: {qpos_max}"
    );
    let n = qvel.len() as f64;
    let mean = qvel.iter().sum::<f64>() / n;
    let std = (qvel.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let beyond = qvel.iter().filter(|v| v.abs() > 0.1).count() as f64 / n;
    assert!(
        mean.abs() < 0.01 && (std - 0.1).abs() < 0.01,
        "mean {mean}, std {std}"
    );
    // A normal σ 0.1 lies beyond ±σ about 32 % of the time; a uniform ±0.1 never.
    assert!((0.25..0.4).contains(&beyond), "beyond σ: {beyond}");
}
