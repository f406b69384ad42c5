//! A batch of independent environments stepped in parallel on all cores (rayon).
//!
//! Owns parallel stepping and automatic resets. Each environment has its own seed, derived
//! from the batch seed and its index, and shares nothing with the others, so a batch gives
//! bit-identical trajectories whatever the number of threads.

use crate::env::{ActionError, EndReason, Env, EnvConfig, StepInfo};
use crate::ground::GroundDesc;
use crate::robot::RobotDesc;
use rayon::prelude::*;

/// The seed of environment `index` in a batch seeded with `seed` (SplitMix64 of both).
pub fn env_seed(seed: u64, index: usize) -> u64 {
    let mut z = seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One environment's outcome of a batch step.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchStep {
    /// The step's reward terms and flags.
    pub info: StepInfo,
    /// The observation after the step (before any reset).
    pub obs: Vec<f64>,
    /// If the episode ended: its return and length. The environment was reset and
    /// [`Batch::observations`] holds the new episode's first observation.
    pub finished: Option<(f64, usize, EndReason)>,
}

/// A batch of environments.
pub struct Batch {
    envs: Vec<Env>,
    obs: Vec<Vec<f64>>,
    returns: Vec<f64>,
}

impl Batch {
    /// One environment per `(robot, ground)`; all reset.
    pub fn new(worlds: &[(RobotDesc, GroundDesc)], config: &EnvConfig, seed: u64) -> Batch {
        let mut envs: Vec<Env> = worlds
            .par_iter()
            .enumerate()
            .map(|(i, (r, g))| Env::new(r, g, config.clone(), env_seed(seed, i)))
            .collect();
        let obs = envs.iter_mut().map(|e| e.reset()).collect();
        Batch {
            returns: vec![0.0; envs.len()],
            envs,
            obs,
        }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The current observation of each environment.
    pub fn observations(&self) -> &[Vec<f64>] {
        &self.obs
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Steps every environment with its action, in parallel; ended episodes are reset.
    pub fn step(&mut self, actions: &[Vec<f64>]) -> Result<Vec<BatchStep>, (usize, ActionError)> {
        if actions.len() != self.envs.len() {
            return Err((
                actions.len().min(self.envs.len()),
                ActionError::WrongLength {
                    got: actions.len(),
                    want: self.envs.len(),
                },
            ));
        }
        let results: Vec<Result<BatchStep, ActionError>> = self
            .envs
            .par_iter_mut()
            .zip(self.obs.par_iter_mut())
            .zip(self.returns.par_iter_mut())
            .zip(actions.par_iter())
            .map(|(((env, obs), ret), action)| {
                let info = env.step(action)?;
                let after = env.observation();
                *ret += info.reward;
                let finished = match info.end {
                    Some(reason) => {
                        let done = (*ret, env.steps(), reason);
                        *ret = 0.0;
                        *obs = env.reset();
                        Some(done)
                    }
                    None => {
                        *obs = after.clone();
                        None
                    }
                };
                Ok(BatchStep {
                    info,
                    obs: after,
                    finished,
                })
            })
            .collect();
        results
            .into_iter()
            .enumerate()
            .map(|(i, r)| r.map_err(|e| (i, e)))
            .collect()
    }
}
