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
