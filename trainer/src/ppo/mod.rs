//! PPO over the task pool, after CleanRL's `ppo_continuous_action.py`; read it top to bottom
//! against the paper's Algorithm 1: hyper-parameters, rollout, GAE, the minibatch loop with
//! its losses, and the metrics, in that order.
//!
//! Differences from CleanRL, each for determinism on any number of threads: every world has
//! its own seeded RNG and a fixed task (a balanced schedule: the pool's tasks are assigned to
//! the worlds round-robin, so each iteration samples every task equally); the observation
//! and reward normalisers are updated from each rollout after it, in world order, and used
//! frozen during the next one; truncated episodes bootstrap with the value of their last
//! observation instead of being treated as terminal.
//!
//! The files: [`rollout`] (step 1), this module (the iteration: reward scaling, GAE, the
//! flattened samples), [`update`] (the minibatch loop and Adam), [`loss`] (PPO's loss and
//! its gradient), [`lockstep`] (the two update threads' handshake), [`shared`] (one set of
//! weights over several skeletons).

pub mod link;
pub mod lockstep;
pub mod loss;
pub mod rollout;
pub mod shared;
pub mod teacher;
pub mod update;

use crate::model::{Model, ObsNorm};
use crate::nn;
use rand::{Rng, SeedableRng};
use rollout::Trajectory;
pub use shared::SharedPpo;
use strider_sim::batch::Batch;
pub use teacher::Teachers;
use update::{Flat, UpdateScratch};

pub use update::{PathTimes, PhaseTimes, UpdatePath, PHASES};

/// PPO hyper-parameters. The defaults are the multitask recipe (docs/results.md): 40 worlds
/// × 128 steps in 8 minibatches, the KL-adaptive learning rate from 1e-3, otherwise
/// CleanRL's settings; [`PpoConfig::cleanrl`] is CleanRL's single-task PPO.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Worlds stepped in parallel.
    pub num_envs: usize,
    /// Steps per world per rollout (`num_envs × num_steps` samples per iteration).
    pub num_steps: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0.
    pub anneal_lr: bool,
    /// Discount.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Minibatches per epoch.
    pub num_minibatches: usize,
    /// Epochs per iteration.
    pub update_epochs: usize,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// Surrogate clip ε.
    pub clip_coef: f64,
    /// Clip the value loss too.
    pub clip_vloss: bool,
    /// Entropy bonus weight.
    pub ent_coef: f64,
    /// Value loss weight.
    pub vf_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Observation clip after normalising.
    pub obs_clip: f64,
    /// Scaled-reward clip.
    pub reward_clip: f64,
    /// Normalise advantages per task over the whole iteration (before the minibatches), so
    /// that every task weighs the same in the policy gradient whatever its return scale.
    pub task_adv_norm: bool,
    /// KL-adaptive learning rate when positive: after each iteration the rate is divided by
    /// 1.5 if the iteration's mean approximate KL exceeded twice this target and multiplied
    /// by 1.5 if it stayed below half of it, within [1e-5, 1e-2]; `anneal_lr` is then
    /// ignored. 0 keeps CleanRL's schedule.
    pub kl_target: f64,
    /// Early stop of the update on the KL (CleanRL's `target_kl`) when positive: after each
    /// epoch, the iteration's remaining epochs are skipped if the approximate KL of the
    /// epoch's last minibatch exceeds this. It bounds how far one iteration moves the policy
    /// whatever the learning rate, where `kl_target` corrects the rate only between
    /// iterations. 0: every epoch runs.
    #[serde(skip_serializing_if = "is_zero")]
    pub target_kl: f64,
    /// Lower bound of the action noise's `log σ`, applied after every update (none: no
    /// bound). Without one, multitask PPO's noise keeps shrinking (σ ≈ 0.02 by 20M env
    /// steps on the three-grounds pool) and the KL-adaptive rate shrinks with it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log_std_min: Option<f64>,
    /// How a run of tasks of several skeletons updates its one set of weights (one
    /// skeleton: no difference); see [`SkeletonUpdate`].
    pub skeleton_update: SkeletonUpdate,
    /// Link-fault augmentation: the percentage of sensor and command frames lost per control
    /// step (0: off). The policy then sees what a controller on a lossy bus sees (a lost
    /// sensor frame's values held from the step that last delivered them; zero action once
    /// a reading has been missing for more than `link_hold_periods` + 1 steps — the
    /// controller's safe state), and a lost command leaves the joint's previous action
    /// applied, as the robot holds it. See [`link`].
    pub link_drop_pct: f64,
    /// Embedding dropout: the probability with which a world reads, for one rollout of
    /// `num_steps`, the robot table's `any` row instead of its robot's, and (independently)
    /// the ground table's `any` row instead of its ground's (0: off; > 0 adds the two rows,
    /// named `any`, to the tables and the blob). The `any` rows learn a policy for a robot or
    /// a ground it is not told, and the task rows what their robot or ground adds to it.
    #[serde(skip_serializing_if = "is_zero")]
    pub embed_dropout: f64,
    /// Periods the simulated controller holds a missing reading past its sensor timeout
    /// (`ControllerConfig::hold_periods`).
    pub link_hold_periods: u32,
    /// Copies of each command frame the simulated controller sends
    /// (`ControllerConfig::command_repeat`): a command is lost only if every copy is.
    pub link_command_repeat: u8,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 40,
            num_steps: 128,
            learning_rate: 1e-3,
            num_minibatches: 8,
            kl_target: 0.01,
            ..PpoConfig::cleanrl()
        }
    }
}

impl PpoConfig {
    /// CleanRL's `ppo_continuous_action.py` settings (its 2,048 samples per iteration as
    /// 8 worlds × 256 steps): the single-task specialists' PPO.
    pub fn cleanrl() -> Self {
        PpoConfig {
            num_envs: 8,
            num_steps: 256,
            learning_rate: 3e-4,
            anneal_lr: true,
            gamma: 0.99,
            gae_lambda: 0.95,
            num_minibatches: 32,
            update_epochs: 10,
            norm_adv: true,
            clip_coef: 0.2,
            clip_vloss: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            obs_clip: 10.0,
            reward_clip: 10.0,
            task_adv_norm: false,
            kl_target: 0.0,
            target_kl: 0.0,
            log_std_min: None,
            skeleton_update: SkeletonUpdate::Joint,
            link_drop_pct: 0.0,
            embed_dropout: 0.0,
            link_hold_periods: strider_runtime::controller::DEFAULT_HOLD_PERIODS,
            link_command_repeat: strider_runtime::controller::DEFAULT_COMMAND_REPEAT,
        }
    }
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The name of the embedding rows [`PpoConfig::embed_dropout`] adds to each table.
pub use strider_runtime::blob::ANY_ROW;

/// How one set of weights learns from several skeletons' samples ([`SharedPpo`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkeletonUpdate {
    /// Each skeleton's `update_epochs` epochs of minibatches in turn, each with its own
    /// KL-adaptive learning rate: the shared weights swing toward each skeleton in turn.
    Sequential,
    /// Every Adam step follows one gradient: the mean over one minibatch of each skeleton's
    /// samples. One learning rate, adapted to the largest of the skeletons' mean KLs.
    #[default]
    Joint,
}

/// Running mean and variance (Welford / Chan's parallel merge), in f64.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunningStat {
    /// Mean.
    pub mean: Vec<f64>,
    /// Variance.
    pub var: Vec<f64>,
    /// Count (starts at 1e-4 as Gymnasium's).
    pub count: f64,
}

impl RunningStat {
    /// For `dim` values.
    pub fn new(dim: usize) -> Self {
        RunningStat {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// The observation normaliser of these statistics, clipping at `clip` (as exported into
    /// the blob).
    pub fn normaliser(&self, clip: f64) -> ObsNorm {
        ObsNorm {
            mean: self.mean.iter().map(|&v| v as f32).collect(),
            var: self.var.iter().map(|&v| v as f32).collect(),
            clip: clip as f32,
            eps: 1e-8,
        }
    }

    /// Merges a batch of rows.
    pub fn update(&mut self, rows: &[Vec<f64>]) {
        if rows.is_empty() {
            return;
        }
        let n = rows.len() as f64;
        let dim = self.mean.len();
        let mut bm = vec![0.0; dim];
        for r in rows {
            for (m, v) in bm.iter_mut().zip(r) {
                *m += v / n;
            }
        }
        let mut bv = vec![0.0; dim];
        for r in rows {
            for ((s, v), m) in bv.iter_mut().zip(r).zip(&bm) {
                *s += (v - m) * (v - m) / n;
            }
        }
        let tot = self.count + n;
        for i in 0..dim {
            let delta = bm[i] - self.mean[i];
            let m_a = self.var[i] * self.count;
            let m_b = bv[i] * n;
            self.var[i] = (m_a + m_b + delta * delta * self.count * n / tot) / tot;
            self.mean[i] += delta * n / tot;
        }
        self.count = tot;
    }
}

/// The learner's state: everything a checkpoint holds.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Learner {
    /// Parameters.
    pub params: Vec<f32>,
    /// Adam first moments.
    pub m: Vec<f32>,
    /// Adam second moments.
    pub v: Vec<f32>,
    /// Adam step.
    pub t: u64,
    /// Observation statistics.
    pub obs_stat: RunningStat,
    /// Discounted-return statistics for reward scaling.
    pub ret_stat: RunningStat,
    /// Running discounted return per world.
    pub returns: Vec<f64>,
    /// Iterations done.
    pub iteration: u64,
    /// Env steps done.
    pub env_steps: u64,
    /// Seed of the minibatch permutations and action noise.
    pub seed: u64,
    /// The KL-adaptive learning rate for the next iteration (`kl_target` > 0; none before
    /// the first iteration).
    #[serde(default)]
    pub adaptive_lr: Option<f64>,
    /// Per teacher (task), the moving average of its training-episode returns since
    /// pretraining ended: what the distillation gate reads ([`teacher`]).
    #[serde(default)]
    pub distill_ema: Vec<Option<f64>>,
}

/// One world's assignment.
#[derive(Clone, Debug)]
pub struct WorldTask {
    /// Task name.
    pub name: String,
    /// Robot row.
    pub robot: usize,
    /// Ground row (on a course, its first stretch's).
    pub ground: usize,
    /// On a terrain course, each stretch's start and ground row: the ground embedding the
    /// policy reads is the stretch's under the torso at each step. Empty: `ground` always.
    pub course: Vec<(f64, usize)>,
}

impl WorldTask {
    /// The world of `task`.
    pub fn of(task: &strider_sim::family::Task) -> WorldTask {
        WorldTask {
            name: task.name.clone(),
            robot: task.robot_id as usize,
            ground: task.ground_id as usize,
            course: task
                .course
                .iter()
                .map(|s| (s.x_start, s.ground_id as usize))
                .collect(),
        }
    }

    /// The ground row with the torso at `x`.
    pub fn ground_at(&self, x: f64) -> usize {
        strider_sim::ground::row_at(&self.course, x, self.ground)
    }
}

/// Parameters held where they are while their Adam moments learn: every gradient goes into
/// their `m` and `v`, then they are put back to `values`. Released, they take Adam's usual
/// steps at once; parameters frozen instead (gradient zeroed, moments at 0) take their first
/// steps of about `lr` in the sign of every gradient together, which moves a trained policy
/// far in one update.
#[derive(Clone, Debug)]
pub struct Held {
    /// `true`: held.
    pub mask: Vec<bool>,
    /// The held parameters' values (the whole vector; only the held entries are read).
    pub values: Vec<f32>,
}

impl Held {
    /// Puts the held parameters of `params[range]` (indices into the whole vector) back.
    pub(super) fn restore(&self, params: &mut [f32], range: std::ops::Range<usize>) {
        let mask = &self.mask[range.clone()];
        let values = &self.values[range.clone()];
        for ((p, &v), &h) in params[range].iter_mut().zip(values).zip(mask) {
            if h {
                *p = v;
            }
        }
    }
}

/// Per-iteration metrics (the literature's names).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Metrics {
    /// Iteration.
    pub iteration: u64,
    /// Env steps so far.
    pub env_steps: u64,
    /// Policy loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Distillation loss `½ · mean ‖μ − a_teacher‖²` (0 without teachers).
    pub distill_loss: f64,
    /// Entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Fraction of clipped ratios.
    pub clipfrac: f64,
    /// Explained variance of the value targets.
    pub explained_variance: f64,
    /// Learning rate used.
    pub learning_rate: f64,
    /// Epochs the update ran (`update_epochs` unless `target_kl` stopped it early).
    pub epochs: usize,
    /// Episodes finished in this rollout, per task: (return sum, count, length sum).
    pub episodes: Vec<(f64, usize, f64)>,
    /// Seconds spent in the rollout.
    pub rollout_s: f64,
    /// Seconds spent in the update.
    pub update_s: f64,
}

/// Trains `model` on `tasks` (one per world, round-robin) — the training loop's state.
pub struct Ppo {
    /// The network.
    pub model: Model,
    /// Hyper-parameters.
    pub config: PpoConfig,
    /// Learner state.
    pub learner: Learner,
    /// The worlds.
    pub batch: Batch,
    /// Task per world.
    pub tasks: Vec<WorldTask>,
    /// Distinct task names, in first-seen order (metrics columns).
    pub task_names: Vec<String>,
    /// Parameters kept fixed (`true`): their gradient is zeroed before the clip and Adam
    /// (few-shot adaptation trains only a new embedding row and the critic). Change it
    /// with [`Ppo::thaw`] when parameters start learning mid-run.
    pub frozen: Option<Vec<bool>>,
    /// Parameters held in place while their Adam moments learn ([`Held`]; set with
    /// [`Ppo::hold`]).
    pub held: Option<Held>,
    /// Keep the observation normaliser as it is (an imported policy's).
    pub freeze_obs_norm: bool,
    /// Per-task teachers to distil while training (none: plain PPO).
    pub teachers: Option<Teachers>,
    total_iterations: u64,
    /// The update's buffers, kept from one iteration to the next (fresh ones page-faulted
    /// through the helper thread's first minibatches of every iteration).
    scratch: UpdateScratch,
    /// When `Some`, the two-thread update adds where its time goes to it (`bench train`).
    pub phase_times: Option<PhaseTimes>,
    /// Which update path runs on two or more threads (default: the faster, measured).
    pub update_path: UpdatePath,
    /// The paths' measured times.
    pub path_times: PathTimes,
}

impl Ppo {
    /// A fresh learner.
    pub fn new(
        model: Model,
        config: PpoConfig,
        batch: Batch,
        tasks: Vec<WorldTask>,
        seed: u64,
        total_steps: u64,
    ) -> Ppo {
        let params = model.init::<f32>(seed);
        let n = params.len();
        let obs_dim = model.spec.obs_dim();
        let worlds = batch.len();
        let mut task_names: Vec<String> = Vec::new();
        for t in &tasks {
            if !task_names.contains(&t.name) {
                task_names.push(t.name.clone());
            }
        }
        let per_iter = (config.num_envs * config.num_steps) as u64;
        Ppo {
            learner: Learner {
                params,
                m: vec![0.0; n],
                v: vec![0.0; n],
                t: 0,
                obs_stat: RunningStat::new(obs_dim),
                ret_stat: RunningStat::new(1),
                returns: vec![0.0; worlds],
                iteration: 0,
                env_steps: 0,
                seed,
                adaptive_lr: None,
                distill_ema: Vec::new(),
            },
            total_iterations: total_steps.div_ceil(per_iter).max(1),
            scratch: UpdateScratch::default(),
            phase_times: None,
            update_path: UpdatePath::Auto,
            path_times: PathTimes::default(),
            frozen: None,
            held: None,
            freeze_obs_norm: false,
            teachers: None,
            model,
            config,
            batch,
            tasks,
            task_names,
        }
    }

    /// Sets the frozen mask to `frozen` for the iterations from now on. Parameters that
    /// were frozen start learning with Adam moments at zero, which the bias correction of
    /// a late step count would turn into steps of about 3·lr in the sign of every gradient
    /// at once; so when any parameter thaws, the step count restarts (the moments of the
    /// parameters that were learning are kept, and their steps are smaller for a few
    /// hundred updates).
    pub fn thaw(&mut self, frozen: Option<Vec<bool>>) {
        let thaws = match (&self.frozen, &frozen) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(was), Some(now)) => was.iter().zip(now).any(|(&w, &n)| w && !n),
        };
        if thaws {
            self.learner.t = 0;
        }
        self.frozen = frozen;
    }

    /// Holds the parameters of `mask` at their current values, their Adam moments learning
    /// ([`Held`]); `None` releases them (the step count goes on: their moments are warm).
    pub fn hold(&mut self, mask: Option<Vec<bool>>) {
        self.held = mask.map(|mask| Held {
            mask,
            values: self.learner.params.clone(),
        });
    }

    /// Whether the policy is held this iteration: `log σ` frozen or held, which only a
    /// critic warm-up does (with the whole actor).
    fn policy_held(&self) -> bool {
        let log_std =
            self.model.layout_log_std()..self.model.layout_log_std() + self.model.spec.joints;
        let all = |m: &[bool]| m[log_std.clone()].iter().all(|&v| v);
        self.frozen.as_deref().is_some_and(all) || self.held.as_ref().is_some_and(|h| all(&h.mask))
    }

    /// Iterations the budget allows.
    pub fn total_iterations(&self) -> u64 {
        self.total_iterations
    }

    /// The observation normaliser to export.
    pub fn obs_norm(&self) -> ObsNorm {
        self.learner.obs_stat.normaliser(self.config.obs_clip)
    }

    /// One iteration: rollout, normaliser updates, GAE, and `update_epochs` epochs of
    /// minibatch updates.
    pub fn iterate(&mut self) -> Metrics {
        let prepared = self.prepare();
        let minibatches = prepared.minibatches(&self.config);
        let samples = self.samples(&prepared);
        let (stats, epochs) = self.epochs(&minibatches, &samples, prepared.lr);
        self.floor_log_std();
        // Whether this iteration pretrained, before `finish` counts its steps.
        let pretraining = self.pretraining();
        let mut metrics = self.finish(prepared, &stats);
        metrics.epochs = epochs;
        if !pretraining {
            self.adapt_learning_rate(metrics.learning_rate, metrics.approx_kl);
        }
        metrics
    }

    /// Raises every `log σ` below `log_std_min` to it (no bound: nothing).
    pub(super) fn floor_log_std(&mut self) {
        let Some(min) = self.config.log_std_min else {
            return;
        };
        let ls = self.model.layout_log_std();
        for p in &mut self.learner.params[ls..ls + self.model.spec.joints] {
            *p = p.max(min as f32);
        }
    }

    /// The update's epochs over `minibatches` (every epoch's in order), stopped after an
    /// epoch whose last minibatch's approximate KL exceeds `target_kl` (none while
    /// distilling, whose loss moves the policy on purpose); returns the minibatches'
    /// statistics and the epochs run.
    fn epochs(
        &mut self,
        minibatches: &[&[usize]],
        s: &Flat<'_>,
        lr: f64,
    ) -> (Vec<[f64; 5]>, usize) {
        let (target, epochs) = (self.config.target_kl, self.config.update_epochs);
        if target <= 0.0 || self.pretraining() {
            return (self.minibatches(minibatches, s, lr), epochs);
        }
        let per_epoch = minibatches.len().div_ceil(epochs.max(1)).max(1);
        let mut stats = Vec::with_capacity(minibatches.len());
        for (e, epoch) in minibatches.chunks(per_epoch).enumerate() {
            stats.extend(self.minibatches(epoch, s, lr));
            if stats.last().is_some_and(|st| st[3] > target) {
                return (stats, e + 1);
            }
        }
        (stats, epochs)
    }

    /// Steps 1–2 of an iteration: the rollout, the normalisers' updates, GAE, the flattened
    /// samples, every epoch's permutation and the learning rate.
    pub(super) fn prepare(&mut self) -> Prepared {
        let cfg = self.config.clone();
        let t0 = std::time::Instant::now();
        let mut trajs = self.rollout();
        let rollout_s = t0.elapsed().as_secs_f64();
        let update_start = std::time::Instant::now();
        let rscale = self.scale_rewards(&trajs);
        // Observation statistics from this rollout (used from the next one on).
        let rows: Vec<Vec<f64>> = trajs
            .iter()
            .flat_map(|t| t.raw_obs.iter().cloned())
            .collect();
        if !self.freeze_obs_norm {
            self.learner.obs_stat.update(&rows);
        }
        let (mut adv, target) = gae(&mut trajs, rscale, &cfg);
        if cfg.task_adv_norm {
            self.normalise_per_task(&mut adv);
        }
        let rollout = self.flatten(&trajs);
        let perms = self.permutations(rollout.logp.len());
        Prepared {
            trajs,
            rollout,
            adv,
            target,
            perms,
            lr: self.learning_rate(),
            rollout_s,
            update_start,
        }
    }

    /// The minibatch loop's view of `prepared`.
    pub(super) fn samples<'a>(&self, prepared: &'a Prepared) -> Flat<'a> {
        let r = &prepared.rollout;
        Flat {
            obs: &r.obs,
            act: &r.act,
            logp: &r.logp,
            vals: &r.vals,
            adv: &prepared.adv,
            target: &prepared.target,
            robot: &r.robot,
            ground: &r.ground,
            teacher: &r.teacher,
            teacher_weight: &r.teacher_weight,
            surrogate: !self.pretraining(),
        }
    }

    /// The end of an iteration whose minibatches gave `stats`: the counters move on and the
    /// metrics are taken (the learning rate's adaptation is the caller's).
    pub(super) fn finish(&mut self, prepared: Prepared, stats: &[[f64; 5]]) -> Metrics {
        let mut sums = [0.0f64; 5];
        for st in stats {
            for (s, v) in sums.iter_mut().zip(st) {
                *s += v;
            }
        }
        let count = stats.len() as f64;
        let total = prepared.rollout.logp.len();
        let (var_y, var_res) = target_variances(&prepared.target, &prepared.rollout.vals, total);
        let episodes = self.finished_episodes(&prepared.trajs);
        if let Some(t) = self.teachers.as_ref().filter(|_| !self.pretraining()) {
            for (w, tr) in prepared.trajs.iter().enumerate() {
                for &(ret, _) in &tr.finished {
                    t.track(&mut self.learner.distill_ema, w, ret);
                }
            }
        }
        self.learner.iteration += 1;
        self.learner.env_steps += total as u64;
        Metrics {
            iteration: self.learner.iteration,
            env_steps: self.learner.env_steps,
            policy_loss: sums[0] / count,
            value_loss: sums[1] / count,
            distill_loss: sums[2] / count,
            entropy: nn::gaussian_entropy(self.model.log_std(&self.learner.params)) as f64,
            approx_kl: sums[3] / count,
            clipfrac: sums[4] / count,
            explained_variance: if var_y > 0.0 {
                1.0 - var_res / var_y
            } else {
                f64::NAN
            },
            learning_rate: prepared.lr,
            // Every epoch; an update that stopped early says so (`iterate`, the joint one).
            epochs: self.config.update_epochs,
            episodes,
            rollout_s: prepared.rollout_s,
            update_s: prepared.update_start.elapsed().as_secs_f64(),
        }
    }

    /// Whether this iteration is pure distillation ([`teacher`]).
    pub(super) fn pretraining(&self) -> bool {
        self.teachers
            .as_ref()
            .is_some_and(|t| t.pretraining(self.learner.env_steps))
    }

    /// This iteration's distillation weight per world (empty without teachers).
    fn distill_weights(&self) -> Vec<f64> {
        self.teachers.as_ref().map_or_else(Vec::new, |t| {
            t.world_weights(self.learner.env_steps, &self.learner.distill_ema)
        })
    }

    /// Tasks on which the distillation gate holds the floor this iteration (none without
    /// teachers; every task without a gate).
    pub fn distill_held(&self) -> usize {
        self.teachers
            .as_ref()
            .map_or(0, |t| t.held(&self.learner.distill_ema))
    }

    /// This iteration's learning rate: CleanRL's (constant or annealed linearly to 0), or
    /// the KL-adaptive one.
    fn learning_rate(&self) -> f64 {
        let cfg = &self.config;
        if self.pretraining() {
            return cfg.learning_rate;
        }
        if cfg.kl_target > 0.0 {
            return self.learner.adaptive_lr.unwrap_or(cfg.learning_rate);
        }
        let frac = 1.0 - self.learner.iteration as f64 / self.total_iterations as f64;
        if cfg.anneal_lr {
            cfg.learning_rate * frac.max(0.0)
        } else {
            cfg.learning_rate
        }
    }

    /// The KL-adaptive rule (`kl_target`): the next iteration's rate from this one's `lr`
    /// and mean approximate KL.
    /// While the policy is held (a critic warm-up: `log σ` frozen with it) the KL is 0 by
    /// construction and says nothing of the rate, which keeps its value for the thaw.
    pub(super) fn adapt_learning_rate(&mut self, lr: f64, approx_kl: f64) {
        let target = self.config.kl_target;
        if target <= 0.0 || self.policy_held() {
            return;
        }
        let next = if approx_kl > 2.0 * target {
            lr / 1.5
        } else if approx_kl < 0.5 * target {
            lr * 1.5
        } else {
            lr
        };
        self.learner.adaptive_lr = Some(next.clamp(1e-5, 1e-2));
    }

    /// Advantages normalised to zero mean and unit variance over each task's samples of
    /// the iteration (`adv` is `[worlds × num_steps]`).
    fn normalise_per_task(&self, adv: &mut [f32]) {
        let steps = self.config.num_steps;
        for name in &self.task_names {
            let worlds: Vec<usize> = (0..self.tasks.len())
                .filter(|&w| &self.tasks[w].name == name)
                .collect();
            let values = || {
                worlds
                    .iter()
                    .flat_map(|&w| adv[w * steps..(w + 1) * steps].iter().map(|&a| a as f64))
            };
            let n = (worlds.len() * steps).max(1) as f64;
            let mean = values().sum::<f64>() / n;
            let var = values().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
            let scale = 1.0 / (var.sqrt() + 1e-8);
            for &w in &worlds {
                for a in &mut adv[w * steps..(w + 1) * steps] {
                    *a = ((*a as f64 - mean) * scale) as f32;
                }
            }
        }
    }

    /// Reward scaling: the discounted return's statistics, updated in world order; returns
    /// the factor (one over the return's standard deviation) each reward is scaled by.
    fn scale_rewards(&mut self, trajs: &[Trajectory]) -> f64 {
        let gamma = self.config.gamma;
        let mut ret_rows = Vec::with_capacity(trajs.len() * self.config.num_steps);
        for (w, tr) in trajs.iter().enumerate() {
            let mut ret = self.learner.returns[w];
            for (k, &r) in tr.rewards.iter().enumerate() {
                ret = ret * gamma + r;
                ret_rows.push(vec![ret]);
                if tr.terminal[k] || tr.bootstrap[k] != 0.0 {
                    ret = 0.0;
                }
            }
            self.learner.returns[w] = ret;
        }
        self.learner.ret_stat.update(&ret_rows);
        1.0 / (self.learner.ret_stat.var[0] + 1e-8).sqrt()
    }

    /// The worlds' trajectories end to end, with each sample's robot and ground row.
    fn flatten(&self, trajs: &[Trajectory]) -> FlatRollout {
        let total = trajs.len() * self.config.num_steps;
        let (od, a_dim) = (self.model.spec.obs_dim(), self.model.spec.joints);
        let mut f = FlatRollout {
            obs: Vec::with_capacity(total * od),
            act: Vec::with_capacity(total * a_dim),
            logp: Vec::with_capacity(total),
            vals: Vec::with_capacity(total),
            robot: Vec::with_capacity(total),
            ground: Vec::with_capacity(total),
            teacher: Vec::new(),
            teacher_weight: Vec::new(),
        };
        let weights = self.distill_weights();
        for (w, tr) in trajs.iter().enumerate() {
            f.obs.extend_from_slice(&tr.obs);
            f.teacher.extend_from_slice(&tr.teacher);
            if let Some(&c) = weights.get(w) {
                f.teacher_weight
                    .extend(std::iter::repeat_n(c as f32, tr.rewards.len()));
            }
            f.act.extend_from_slice(&tr.actions);
            f.logp.extend_from_slice(&tr.logp);
            f.vals.extend_from_slice(&tr.values);
            f.robot
                .extend(std::iter::repeat_n(tr.robot, tr.rewards.len()));
            f.ground.extend_from_slice(&tr.ground[..tr.rewards.len()]);
        }
        f
    }

    /// Every epoch's permutation of the `total` samples, drawn first (the generator serves
    /// nothing else here); the minibatches then follow in order.
    fn permutations(&self, total: usize) -> Vec<Vec<usize>> {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(
            self.learner.seed ^ 0x5EED ^ self.learner.iteration,
        );
        (0..self.config.update_epochs)
            .map(|_| {
                let mut perm: Vec<usize> = (0..total).collect();
                for i in (1..total).rev() {
                    perm.swap(i, rng.random_range(0..=i));
                }
                perm
            })
            .collect()
    }

    /// Episodes finished in the rollout, per task: (return sum, count, length sum).
    fn finished_episodes(&self, trajs: &[Trajectory]) -> Vec<(f64, usize, f64)> {
        let mut episodes = vec![(0.0, 0usize, 0.0); self.task_names.len()];
        for (w, tr) in trajs.iter().enumerate() {
            let k = self
                .task_names
                .iter()
                .position(|n| n == &self.tasks[w].name)
                .unwrap_or(0);
            for &(ret, len) in &tr.finished {
                episodes[k].0 += ret;
                episodes[k].1 += 1;
                episodes[k].2 += len as f64;
            }
        }
        episodes
    }
}

/// A rollout's samples end to end (observations already normalised).
struct FlatRollout {
    obs: Vec<f32>,
    act: Vec<f32>,
    logp: Vec<f32>,
    vals: Vec<f32>,
    robot: Vec<usize>,
    ground: Vec<usize>,
    /// The teachers' actions `[n × joints]` (empty without teachers).
    teacher: Vec<f32>,
    /// Each sample's distillation weight (empty without teachers).
    teacher_weight: Vec<f32>,
}

/// An iteration's samples, ready for the minibatch loop ([`Ppo::prepare`]).
pub(super) struct Prepared {
    trajs: Vec<Trajectory>,
    rollout: FlatRollout,
    adv: Vec<f32>,
    target: Vec<f32>,
    /// Every epoch's permutation of the samples.
    perms: Vec<Vec<usize>>,
    /// This iteration's learning rate.
    pub lr: f64,
    rollout_s: f64,
    update_start: std::time::Instant,
}

impl Prepared {
    /// The minibatches in order: each epoch's permutation cut into `num_minibatches`.
    pub(super) fn minibatches(&self, cfg: &PpoConfig) -> Vec<&[usize]> {
        let mb = (self.rollout.logp.len() / cfg.num_minibatches.max(1)).max(1);
        self.perms.iter().flat_map(|p| p.chunks(mb)).collect()
    }

    /// The minibatches in order, each epoch's permutation cut into exactly
    /// `num_minibatches` runs whose lengths differ by at most one (some empty when there
    /// are fewer samples): the joint update pairs every skeleton's `j`-th. When the samples
    /// divide evenly these are [`Prepared::minibatches`].
    pub(super) fn even_minibatches(&self, cfg: &PpoConfig) -> Vec<&[usize]> {
        let n = cfg.num_minibatches.max(1);
        let total = self.rollout.logp.len();
        let (len, longer) = (total / n, total % n);
        let mut out = Vec::with_capacity(self.perms.len() * n);
        for p in &self.perms {
            let mut start = 0;
            for i in 0..n {
                let end = start + len + usize::from(i < longer);
                out.push(&p[start..end]);
                start = end;
            }
        }
        out
    }
}

/// Step 2, GAE(λ) per world on the scaled, clipped rewards: the advantages and the value
/// targets, `[worlds × num_steps]`.
fn gae(trajs: &mut [Trajectory], rscale: f64, cfg: &PpoConfig) -> (Vec<f32>, Vec<f32>) {
    let steps = cfg.num_steps;
    let mut adv = vec![0.0f32; trajs.len() * steps];
    let mut target = vec![0.0f32; trajs.len() * steps];
    for (w, tr) in trajs.iter_mut().enumerate() {
        let n = tr.rewards.len();
        let mut last = 0.0f64;
        for k in (0..n).rev() {
            let r = (tr.rewards[k] * rscale).clamp(-cfg.reward_clip, cfg.reward_clip);
            let (next_v, nonterminal) = if tr.bootstrap[k] != 0.0 {
                (tr.bootstrap[k], 1.0)
            } else if tr.terminal[k] {
                (0.0, 0.0)
            } else if k + 1 < n {
                (tr.values[k + 1] as f64, 1.0)
            } else {
                (tr.last_value as f64, 1.0)
            };
            // An episode boundary stops the λ-accumulation too.
            let cont = if tr.terminal[k] || tr.bootstrap[k] != 0.0 {
                0.0
            } else {
                1.0
            };
            let delta = r + cfg.gamma * next_v * nonterminal - tr.values[k] as f64;
            last = delta + cfg.gamma * cfg.gae_lambda * cont * last;
            adv[w * steps + k] = last as f32;
            target[w * steps + k] = (last + tr.values[k] as f64) as f32;
        }
    }
    (adv, target)
}

/// The value targets' total squared deviation from their mean over the `samples`
/// collected, and from the values (explained variance is one minus their ratio).
fn target_variances(target: &[f32], vals: &[f32], samples: usize) -> (f64, f64) {
    let mean_t = target.iter().map(|&v| v as f64).sum::<f64>() / samples.max(1) as f64;
    let vy = target
        .iter()
        .map(|&v| (v as f64 - mean_t).powi(2))
        .sum::<f64>();
    let vr = target
        .iter()
        .zip(vals)
        .map(|(&t, &v)| (t as f64 - v as f64).powi(2))
        .sum::<f64>();
    (vy, vr)
}
