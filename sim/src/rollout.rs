//! Reference rollouts: the fixed action sequences of the MuJoCo ground truth, and the CSV
//! layout they are compared in.
//!
//! Owns the column layout shared with the MuJoCo references (`sim/tests/data/*.csv`)
//! (`t, a0.., obs0.., reward, terminated, x_velocity, qpos0.., qvel0.., ncon`; row `t = -1`
//! is the reset observation) so that the fidelity tests read both alike.

use crate::env::Env;
use std::fmt::Write as _;

/// A reference action sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReferenceActions {
    /// `a_t[k] = 0.5 sin(0.1 t + k)`.
    Sine,
    /// All zeros (the passive drop).
    Zero,
}

impl ReferenceActions {
    /// The action of step `t` for joint `k`.
    pub fn action(self, t: usize, k: usize) -> f64 {
        match self {
            ReferenceActions::Sine => 0.5 * (0.1 * t as f64 + k as f64).sin(),
            ReferenceActions::Zero => 0.0,
        }
    }

    /// The length of the reference file for this sequence.
    pub fn reference_steps(self) -> usize {
        match self {
            ReferenceActions::Sine => 300,
            ReferenceActions::Zero => 200,
        }
    }
}

/// One row of a rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutRow {
    /// Step index (−1 for the reset row).
    pub t: i64,
    /// Action applied (empty on the reset row).
    pub action: Vec<f64>,
    /// Observation after the step.
    pub obs: Vec<f64>,
    /// Reward (NaN on the reset row).
    pub reward: f64,
    /// Terminated after this step.
    pub terminated: bool,
    /// x velocity over the step.
    pub x_velocity: f64,
    /// Generalized positions.
    pub qpos: Vec<f64>,
    /// Generalized velocities.
    pub qvel: Vec<f64>,
    /// Active contact points.
    pub ncon: usize,
}

/// Runs `steps` steps from the noise-free reset, continuing after termination as the
/// reference does.
pub fn run(env: &mut Env, actions: ReferenceActions, steps: usize) -> Vec<RolloutRow> {
    let n = env.action_dim();
    let qpos0 = env.state().qpos.clone();
    let mut init = qpos0;
    init[2..].iter_mut().for_each(|q| *q = 0.0);
    let zeros = vec![0.0; init.len()];
    let obs = env.reset_to(&init, &zeros);
    let mut rows = vec![RolloutRow {
        t: -1,
        action: Vec::new(),
        obs,
        reward: f64::NAN,
        terminated: false,
        x_velocity: f64::NAN,
        qpos: env.state().qpos.clone(),
        qvel: env.state().qvel.clone(),
        ncon: env.world().num_contacts(),
    }];
    for t in 0..steps {
        let a: Vec<f64> = (0..n).map(|k| actions.action(t, k)).collect();
        let Ok(info) = env.step(&a) else { break };
        rows.push(RolloutRow {
            t: t as i64,
            action: a,
            obs: env.observation(),
            reward: info.reward,
            terminated: info.terminated,
            x_velocity: info.x_velocity,
            qpos: env.state().qpos.clone(),
            qvel: env.state().qvel.clone(),
            ncon: env.world().num_contacts(),
        });
        if info.end == Some(crate::env::EndReason::PhysicsBlowUp) {
            break;
        }
    }
    rows
}

/// Writes rows in the reference CSV layout.
pub fn to_csv(rows: &[RolloutRow]) -> String {
    let Some(last) = rows.last() else {
        return String::new();
    };
    let (na, no, nq) = (last.action.len(), last.obs.len(), last.qpos.len());
    let mut s = String::from("t");
    (0..na).for_each(|k| write!(s, ",a{k}").unwrap_or(()));
    (0..no).for_each(|k| write!(s, ",obs{k}").unwrap_or(()));
    s.push_str(",reward,terminated,x_velocity");
    (0..nq).for_each(|k| write!(s, ",qpos{k}").unwrap_or(()));
    (0..nq).for_each(|k| write!(s, ",qvel{k}").unwrap_or(()));
    s.push_str(",ncon\n");
    for r in rows {
        write!(s, "{}", r.t).unwrap_or(());
        if r.t < 0 {
            s.push_str(&",".repeat(na));
        } else {
            r.action
                .iter()
                .for_each(|v| write!(s, ",{v}").unwrap_or(()));
        }
        r.obs.iter().for_each(|v| write!(s, ",{v}").unwrap_or(()));
        if r.t < 0 {
            s.push_str(",,,");
        } else {
            write!(s, ",{},{},{}", r.reward, r.terminated as u8, r.x_velocity).unwrap_or(());
        }
        r.qpos
            .iter()
            .chain(&r.qvel)
            .for_each(|v| write!(s, ",{v}").unwrap_or(()));
        writeln!(s, ",{}", r.ncon).unwrap_or(());
    }
    s
}
