//! Distillation from per-task teachers while PPO trains (kickstarting, Schmitt et al.
//! 2018): each task has a teacher policy (a blob — typically that task's single-task
//! specialist), which labels every rollout sample with its deterministic action on the
//! observation the student saw; the update adds `c · ½ · mean ‖μ(o) − a_teacher(o)‖²` to
//! PPO's loss ([`super::loss`]). The weight `c` is `coef` while pretraining (below), then
//! decays linearly to `floor` at `decay_steps` env steps and stays there (`floor` 0: the
//! run is plain PPO from then on).
//!
//! The first `pretrain_steps` env steps are pure distillation (DAgger, Ross et al. 2011):
//! the policy learns from the distillation term alone (PPO's surrogate is off, the
//! learning rate stays at its configured value), and each step's action is the teacher's
//! with a probability falling linearly from 1 to 0 over the phase, otherwise the
//! student's — so the student first sees the states its teacher visits, then its own.
//! Afterwards the student drives and PPO trains with the decaying distillation term. The
//! labels are always the teacher's action on the observation the student saw; the critic
//! learns from PPO's targets from the start.

use super::WorldTask;
use strider_runtime::blob::{Policy, MAX_OBS};
use strider_runtime::model::{forward, Workspace};

/// The teachers of a run and the distillation weight's schedule.
#[derive(Clone, Debug)]
pub struct Teachers {
    /// The teachers' blobs (validated at construction).
    blobs: Vec<Vec<u8>>,
    /// Per world: its teacher's blob index and the task's robot and ground rows in it.
    worlds: Vec<(usize, u16, u16)>,
    /// The weight at the start.
    pub coef: f64,
    /// The env step at which the weight has decayed linearly to `floor`.
    pub decay_steps: u64,
    /// The weight's lower bound after pretraining.
    pub floor: f64,
    /// Env steps of pure distillation at the start.
    pub pretrain_steps: u64,
}

impl Teachers {
    /// Teachers for `worlds` from `(task, blob)` pairs (one per task the worlds run); every
    /// world's task needs a teacher whose blob knows its robot and ground and has the
    /// student's observation and action lengths `(obs_dim, action_dim)`.
    pub fn new(
        by_task: Vec<(String, Vec<u8>)>,
        worlds: &[WorldTask],
        (obs_dim, action_dim): (usize, usize),
        (coef, floor): (f64, f64),
        (decay_steps, pretrain_steps): (u64, u64),
    ) -> Result<Teachers, String> {
        // Each teacher's rows for its own task, from one parse of its blob.
        let mut task_rows = Vec::with_capacity(by_task.len());
        for (task, blob) in &by_task {
            let p = Policy::from_bytes(blob).map_err(|e| format!("teacher of {task}: {e}"))?;
            let arch = &p.manifest.arch;
            if (arch.obs_dim as usize, arch.action_dim as usize) != (obs_dim, action_dim) {
                return Err(format!(
                    "teacher of {task} maps {} observation values to {} actions, the student {obs_dim} to {action_dim}",
                    arch.obs_dim, arch.action_dim
                ));
            }
            let (robot, ground) = task.split_once(':').unwrap_or((task, ""));
            let ids = p.robot_id(robot).zip(p.ground_id(ground)).ok_or_else(|| {
                format!("the teacher of {task} has no robot `{robot}` or ground `{ground}`")
            })?;
            task_rows.push(ids);
        }
        let mut rows = Vec::with_capacity(worlds.len());
        for w in worlds {
            let k = by_task
                .iter()
                .position(|(t, _)| t == &w.name)
                .ok_or_else(|| format!("no teacher for task {}", w.name))?;
            rows.push((k, task_rows[k].0, task_rows[k].1));
        }
        Ok(Teachers {
            blobs: by_task.into_iter().map(|(_, b)| b).collect(),
            worlds: rows,
            coef,
            decay_steps,
            floor,
            pretrain_steps,
        })
    }

    /// Whether the iteration starting after `env_steps` env steps is pure distillation.
    pub fn pretraining(&self, env_steps: u64) -> bool {
        env_steps < self.pretrain_steps
    }

    /// The probability that a step's action is the teacher's, after `env_steps`.
    pub fn drive_probability(&self, env_steps: u64) -> f64 {
        if !self.pretraining(env_steps) {
            return 0.0;
        }
        1.0 - env_steps as f64 / self.pretrain_steps as f64
    }

    /// The weight after `env_steps` env steps: `coef` while pretraining, then falling
    /// linearly to `floor` at `decay_steps`.
    pub fn coef_at(&self, env_steps: u64) -> f64 {
        if self.pretraining(env_steps) {
            return self.coef;
        }
        let (from, to) = (self.pretrain_steps as f64, self.decay_steps as f64);
        if to <= from {
            return self.floor;
        }
        let left = (1.0 - (env_steps as f64 - from) / (to - from)).clamp(0.0, 1.0);
        self.floor + (self.coef - self.floor) * left
    }

    /// The teachers' policies, parsed from their validated blobs.
    pub(super) fn policies(&self) -> Vec<Policy<'_>> {
        self.blobs
            .iter()
            .map(|b| Policy::from_bytes(b).expect("validated at construction"))
            .collect()
    }

    /// World `world`'s teacher action on the raw observation `raw` into `out`.
    pub(super) fn label(
        &self,
        policies: &[Policy<'_>],
        ws: &mut Workspace,
        world: usize,
        raw: &[f64],
        out: &mut [f32],
    ) {
        let (k, robot, ground) = self.worlds[world];
        let mut obs = [0.0f32; MAX_OBS];
        let n = raw.len().min(MAX_OBS);
        for (o, &v) in obs.iter_mut().zip(raw) {
            *o = v as f32;
        }
        // Lengths and rows were checked at construction: the pass cannot be refused.
        forward(&policies[k], ws, &obs[..n], robot, ground, out).expect("checked teacher");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(floor: f64) -> Teachers {
        Teachers {
            blobs: Vec::new(),
            worlds: Vec::new(),
            coef: 1.0,
            decay_steps: 300,
            floor,
            pretrain_steps: 100,
        }
    }

    #[test]
    fn the_weight_decays_from_coef_to_its_floor_and_stays() {
        let t = schedule(0.0);
        assert_eq!(t.coef_at(50), 1.0);
        assert_eq!(t.coef_at(200), 0.5);
        assert_eq!(t.coef_at(400), 0.0);
        let held = schedule(0.4);
        assert_eq!(held.coef_at(100), 1.0);
        assert!((held.coef_at(200) - 0.7).abs() < 1e-12);
        assert_eq!(held.coef_at(300), 0.4);
        assert_eq!(held.coef_at(10_000), 0.4);
    }
}
