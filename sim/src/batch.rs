//! A batch of independent environments stepped in parallel on all cores (rayon).
//!
//! Owns parallel stepping and automatic resets. Each environment has its own seed, derived
//! from the batch seed and its index, and shares nothing with the others, so a batch gives
//! bit-identical trajectories whatever the number of threads.
//!
//! Two ways to step: [`Batch::step`] moves every environment by one step in lock-step (one
//! parallel region per step), and [`Batch::par_chunks`] hands each thread a contiguous
//! chunk of [`Slot`]s to run for as long as the caller likes, which avoids waking the
//! thread pool every step (on 2 cores a lock-step round of a few environments is too
//! short to pay for it).

pub use crate::env::env_seed;
use crate::env::{ActionError, EndReason, Env, EnvConfig, StepInfo};
use crate::ground::GroundDesc;
use crate::robot::RobotDesc;
use rayon::prelude::*;

/// One environment's outcome of a step.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchStep {
    /// The step's reward terms and flags.
    pub info: StepInfo,
    /// The observation after the step (before any reset).
    pub obs: Vec<f64>,
    /// If the episode ended: its return, length and reason. The environment was reset and
    /// its [`Slot::obs`] holds the new episode's first observation.
    pub finished: Option<(f64, usize, EndReason)>,
}

/// One environment of a batch, with its current observation and running return.
pub struct Slot {
    /// Index in the batch.
    pub index: usize,
    /// The environment.
    pub env: Env,
    /// The current observation (the next action's input).
    pub obs: Vec<f64>,
    /// Return of the running episode so far.
    pub ret: f64,
    /// Actions since the last reset, flat (`action_dim` per step): with the episode index
    /// they reproduce the world. Flat so that the step does not allocate.
    pub actions: Vec<f64>,
}

/// What reproduces one world bit for bit: its current episode's index and the actions
/// taken since that episode's reset (the simulator is deterministic).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorldSnapshot {
    /// Index of the running episode.
    pub episode: u64,
    /// Actions since its reset.
    pub actions: Vec<Vec<f64>>,
}

impl Slot {
    /// Steps the environment; an ended episode is reset (its return reported).
    pub fn step(&mut self, action: &[f64]) -> Result<BatchStep, ActionError> {
        let info = self.env.step(action)?;
        self.actions.extend_from_slice(action);
        let after = self.env.observation();
        self.ret += info.reward;
        let finished = match info.end {
            Some(reason) => {
                let done = (self.ret, self.env.steps(), reason);
                self.ret = 0.0;
                self.actions.clear();
                self.obs = self.env.reset();
                Some(done)
            }
            None => {
                self.obs.clone_from(&after);
                None
            }
        };
        Ok(BatchStep {
            info,
            obs: after,
            finished,
        })
    }
}

/// A batch of environments.
pub struct Batch {
    slots: Vec<Slot>,
}

impl Batch {
    /// One environment per `(robot, ground)`, each with its robot's episode rules
    /// ([`EnvConfig::of`]); all reset.
    pub fn new(worlds: &[(RobotDesc, GroundDesc)], seed: u64) -> Batch {
        Self::build(worlds, None, seed)
    }

    /// One environment per `(robot, ground)`, all with the rules `config`; all reset.
    pub fn with_config(worlds: &[(RobotDesc, GroundDesc)], config: &EnvConfig, seed: u64) -> Batch {
        Self::build(worlds, Some(config), seed)
    }

    fn build(worlds: &[(RobotDesc, GroundDesc)], config: Option<&EnvConfig>, seed: u64) -> Batch {
        let slots = worlds
            .par_iter()
            .enumerate()
            .map(|(i, (r, g))| {
                let rules = config.cloned().unwrap_or_else(|| EnvConfig::of(r));
                let mut env = Env::new(r, g, rules, env_seed(seed, i));
                let obs = env.reset();
                Slot {
                    index: i,
                    env,
                    obs,
                    ret: 0.0,
                    actions: Vec::new(),
                }
            })
            .collect();
        Batch { slots }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The environments with their state.
    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    /// Steps every environment with its action, in parallel; ended episodes are reset.
    pub fn step(&mut self, actions: &[Vec<f64>]) -> Result<Vec<BatchStep>, (usize, ActionError)> {
        if actions.len() != self.slots.len() {
            return Err((
                0,
                ActionError::WrongLength {
                    got: actions.len(),
                    want: self.slots.len(),
                },
            ));
        }
        let results: Vec<Result<BatchStep, ActionError>> = self
            .slots
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(slot, action)| slot.step(action))
            .collect();
        results
            .into_iter()
            .enumerate()
            .map(|(i, r)| r.map_err(|e| (i, e)))
            .collect()
    }

    /// What reproduces every world (see [`WorldSnapshot`]).
    pub fn snapshot(&self) -> Vec<WorldSnapshot> {
        self.slots
            .iter()
            .map(|s| WorldSnapshot {
                episode: s.env.episodes().saturating_sub(1),
                actions: s
                    .actions
                    .chunks(s.env.action_dim().max(1))
                    .map(<[f64]>::to_vec)
                    .collect(),
            })
            .collect()
    }

    /// Puts every world back where a [`Batch::snapshot`] of a batch of the same worlds and
    /// seed left it, by resetting to the episode and replaying its actions.
    pub fn restore(&mut self, snap: &[WorldSnapshot]) -> Result<(), String> {
        if snap.len() != self.slots.len() {
            return Err(format!(
                "snapshot of {} worlds for a batch of {}",
                snap.len(),
                self.slots.len()
            ));
        }
        self.slots
            .par_iter_mut()
            .zip(snap.par_iter())
            .map(|(slot, w)| {
                slot.env.set_episodes(w.episode);
                slot.obs = slot.env.reset();
                slot.ret = 0.0;
                slot.actions.clear();
                for a in &w.actions {
                    let step = slot
                        .step(a)
                        .map_err(|e| format!("world {}: {e}", slot.index))?;
                    if step.finished.is_some() {
                        return Err(format!(
                            "world {}: the replayed episode ended early",
                            slot.index
                        ));
                    }
                }
                Ok(())
            })
            .collect()
    }

    /// Runs `work` on contiguous chunks of slots in parallel, one chunk per thread of the
    /// current rayon pool; returns the chunks' results in slot order.
    pub fn par_chunks<R: Send>(&mut self, work: impl Fn(&mut [Slot]) -> R + Sync + Send) -> Vec<R> {
        let threads = rayon::current_num_threads().max(1);
        let chunk = self.slots.len().div_ceil(threads).max(1);
        self.slots.par_chunks_mut(chunk).map(&work).collect()
    }
}
