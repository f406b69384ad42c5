//! Distillation from per-task teachers while PPO trains (kickstarting, Schmitt et al.
//! 2018): each task has a teacher policy (a blob — typically that task's single-task
//! specialist), which labels every rollout sample with its deterministic action on the
//! observation the student saw; the update adds `c · ½ · mean ‖μ(o) − a_teacher(o)‖²` to
//! PPO's loss ([`super::loss`]). The weight `c` is `coef` while pretraining (below), then
//! decays linearly to `floor` at `decay_steps` env steps and stays there (`floor` 0: the
//! run is plain PPO from then on).
//!
//! With a gate, the floor holds only where the student lags: on a task whose training
//! episodes' return (an exponential moving average over the task's episodes since
//! pretraining ended) is below `gate` × its teacher's evaluated return; the other tasks'
//! weight decays to 0, so PPO is free to go beyond the teacher where the student already
//! matches it and keeps pulling toward the teacher where it does not.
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
    /// The floor holds on a task while the student's return there is below `gate` × its
    /// teacher's (0: on every task).
    pub gate: f64,
    /// Per teacher, its evaluated mean return (what the gate compares with).
    returns: Vec<f64>,
}

/// The weight of each new episode's return in a task's moving average (the gate's): about
/// the last 20 episodes count.
pub const GATE_EMA_RATE: f64 = 0.05;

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
            gate: 0.0,
            returns: Vec::new(),
        })
    }

    /// The same teachers with the floor held only on lagging tasks: `returns` are the
    /// teachers' evaluated mean returns, in the order of construction's `by_task`.
    pub fn gated(mut self, gate: f64, returns: Vec<f64>) -> Result<Teachers, String> {
        if gate > 0.0 && returns.len() != self.blobs.len() {
            return Err(format!(
                "{} teacher returns for {} teachers",
                returns.len(),
                self.blobs.len()
            ));
        }
        self.gate = gate;
        self.returns = returns;
        Ok(self)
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
        self.weight_at(env_steps, self.floor)
    }

    /// The schedule with lower bound `floor`.
    fn weight_at(&self, env_steps: u64, floor: f64) -> f64 {
        if self.pretraining(env_steps) {
            return self.coef;
        }
        let (from, to) = (self.pretrain_steps as f64, self.decay_steps as f64);
        if to <= from {
            return floor;
        }
        let left = (1.0 - (env_steps as f64 - from) / (to - from)).clamp(0.0, 1.0);
        floor + (self.coef - floor) * left
    }

    /// Whether the gate holds the floor on teacher `k`'s task, given each task's moving
    /// average `ema` (none yet: held).
    pub fn holds(&self, k: usize, ema: &[Option<f64>]) -> bool {
        if self.gate <= 0.0 {
            return true;
        }
        match ema.get(k).copied().flatten() {
            Some(r) => r < self.gate * self.returns[k],
            None => true,
        }
    }

    /// Each world's weight after `env_steps`: the schedule, with the floor where the gate
    /// holds it and 0 elsewhere.
    pub fn world_weights(&self, env_steps: u64, ema: &[Option<f64>]) -> Vec<f64> {
        self.worlds
            .iter()
            .map(|&(k, _, _)| {
                let floor = if self.holds(k, ema) { self.floor } else { 0.0 };
                self.weight_at(env_steps, floor)
            })
            .collect()
    }

    /// Tasks (teachers) whose floor the gate holds.
    pub fn held(&self, ema: &[Option<f64>]) -> usize {
        (0..self.blobs.len())
            .filter(|&k| self.holds(k, ema))
            .count()
    }

    /// Moves the moving average of world `world`'s task by one finished episode's return.
    pub fn track(&self, ema: &mut Vec<Option<f64>>, world: usize, ret: f64) {
        if ema.len() != self.blobs.len() {
            ema.resize(self.blobs.len(), None);
        }
        let e = &mut ema[self.worlds[world].0];
        *e = Some(e.map_or(ret, |m| m + GATE_EMA_RATE * (ret - m)));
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
            gate: 0.0,
            returns: Vec::new(),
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

    #[test]
    fn the_gate_holds_the_floor_only_where_the_student_lags() {
        let mut t = schedule(1.0);
        t.blobs = vec![Vec::new(), Vec::new()];
        // Worlds 0 and 2 run task 0, world 1 task 1.
        t.worlds = vec![(0, 0, 0), (1, 1, 1), (0, 0, 0)];
        let t = t.gated(0.8, vec![1000.0, 2000.0]).expect("gated");
        let mut ema = Vec::new();
        // No episode yet: every task is held.
        assert_eq!(t.world_weights(10_000, &ema), [1.0, 1.0, 1.0]);
        t.track(&mut ema, 0, 900.0);
        t.track(&mut ema, 1, 1000.0);
        assert_eq!(ema, [Some(900.0), Some(1000.0)]);
        // Task 0 matches 0.8 of its teacher and decays to 0; task 1 does not and stays.
        assert_eq!(t.world_weights(10_000, &ema), [0.0, 1.0, 0.0]);
        assert_eq!(t.held(&ema), 1);
        // While pretraining every task gets `coef`; halfway through the decay task 0 is at
        // half of it.
        assert_eq!(t.world_weights(50, &ema), [1.0, 1.0, 1.0]);
        assert_eq!(t.world_weights(200, &ema), [0.5, 1.0, 0.5]);
        // The average moves by GATE_EMA_RATE of each new episode's difference.
        // A fall below 0.8 of the teacher holds task 0 again.
        t.track(&mut ema, 2, -5000.0);
        assert!((ema[0].unwrap() - (900.0 - GATE_EMA_RATE * 5900.0)).abs() < 1e-9);
        assert_eq!(t.world_weights(10_000, &ema), [1.0, 1.0, 1.0]);
        // Without a gate the floor holds everywhere.
        let plain = schedule(0.4);
        assert!(plain.holds(0, &[Some(1e9)]));
    }
}
