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

use crate::model::{Cache, Model, ObsNorm, Pool};
use crate::nn;
use crate::wide;
use rand::{Rng, SeedableRng};
use std::sync::atomic::{AtomicU64, Ordering};
use strider_sim::batch::{env_seed, Batch, Slot};

/// PPO hyper-parameters (defaults: CleanRL's).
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
}

impl Default for PpoConfig {
    fn default() -> Self {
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
        }
    }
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
}

/// One world's assignment.
#[derive(Clone, Debug)]
pub struct WorldTask {
    /// Task name.
    pub name: String,
    /// Robot row.
    pub robot: usize,
    /// Ground row.
    pub ground: usize,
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
    /// Episodes finished in this rollout, per task: (return sum, count, length sum).
    pub episodes: Vec<(f64, usize, f64)>,
    /// Seconds spent in the rollout.
    pub rollout_s: f64,
    /// Seconds spent in the update.
    pub update_s: f64,
}

/// The rollout buffer of one world.
#[derive(Clone, Debug, Default)]
struct Trajectory {
    obs: Vec<f32>,
    raw_obs: Vec<Vec<f64>>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f64>,
    terminal: Vec<bool>,
    /// Bootstrap value added at truncations (already discounted by γ).
    bootstrap: Vec<f64>,
    last_value: f32,
    finished: Vec<(f64, usize)>,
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
    /// (few-shot adaptation trains only a new embedding row and the critic).
    pub frozen: Option<Vec<bool>>,
    /// Keep the observation normaliser as it is (an imported policy's).
    pub freeze_obs_norm: bool,
    total_iterations: u64,
    /// The update's buffers, kept from one iteration to the next (fresh ones page-faulted
    /// through the helper thread's first minibatches of every iteration).
    scratch: UpdateScratch,
    /// When `Some`, the two-thread update adds where its time goes to it (`bench train`).
    pub phase_times: Option<PhaseTimes>,
}

/// Where a two-thread update's time goes, per side, summed over its minibatches.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseTimes {
    /// Minibatches timed.
    pub minibatches: usize,
    /// Per side, seconds in each of [`PHASES`].
    pub seconds: [[f64; PHASES.len()]; 2],
}

/// The phases of a minibatch on each side of the two-thread update ([`Ppo::minibatches`]):
/// its chunk's gradient, the wait for the partner's, the sum of its half of the gradient
/// (and the norm's estimate), the wait for the partner's estimate, the Adam step on its
/// half (and the mailbox), the wait for the partner's half, the copy of that half.
pub const PHASES: [&str; 7] = [
    "gradient",
    "wait_gradient",
    "sum",
    "wait_sum",
    "adam",
    "wait_adam",
    "copy",
];

/// [`PhaseTimes`]' stopwatch on one side (no clock read when off).
struct Laps {
    last: Option<std::time::Instant>,
    seconds: [f64; PHASES.len()],
}

impl Laps {
    fn new(on: bool) -> Self {
        Laps {
            last: on.then(std::time::Instant::now),
            seconds: [0.0; PHASES.len()],
        }
    }

    /// Adds the time since the last lap to phase `k`.
    fn lap(&mut self, k: usize) {
        if let Some(t) = self.last.as_mut() {
            let now = std::time::Instant::now();
            self.seconds[k] += (now - *t).as_secs_f64();
            *t = now;
        }
    }
}

/// See [`Ppo::minibatches`]: per side, a buffer pool and the summed-gradient and mailbox
/// halves; the helper's parameter and moment copy.
#[derive(Debug, Default)]
struct UpdateScratch {
    pools: [Pool<f32>; 2],
    summed: [Vec<f32>; 2],
    mailbox: [Vec<f32>; 2],
    mirror: Option<Learner>,
}

/// The observation normaliser of the running statistics (as exported into the blob).
fn obs_normaliser(stat: &RunningStat, clip: f64) -> ObsNorm {
    ObsNorm {
        mean: stat.mean.iter().map(|&v| v as f32).collect(),
        var: stat.var.iter().map(|&v| v as f32).collect(),
        clip: clip as f32,
        eps: 1e-8,
    }
}

/// `raw` (f64, from the simulator) normalised into `out`.
fn apply_norm(norm: &ObsNorm, raw: &[f64], out: &mut [f32]) {
    let r: Vec<f32> = raw.iter().map(|&v| v as f32).collect();
    norm.apply(&r, out);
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
            },
            total_iterations: total_steps.div_ceil(per_iter).max(1),
            scratch: UpdateScratch::default(),
            phase_times: None,
            frozen: None,
            freeze_obs_norm: false,
            model,
            config,
            batch,
            tasks,
            task_names,
        }
    }

    /// Iterations the budget allows.
    pub fn total_iterations(&self) -> u64 {
        self.total_iterations
    }

    /// The observation normaliser to export.
    pub fn obs_norm(&self) -> ObsNorm {
        ObsNorm {
            mean: self
                .learner
                .obs_stat
                .mean
                .iter()
                .map(|&v| v as f32)
                .collect(),
            var: self
                .learner
                .obs_stat
                .var
                .iter()
                .map(|&v| v as f32)
                .collect(),
            clip: self.config.obs_clip as f32,
            eps: 1e-8,
        }
    }

    /// Step 1, the rollout: every world runs `num_steps` steps with the current policy, in
    /// parallel, each thread over its own chunk of worlds (no per-step synchronisation).
    fn rollout(&mut self) -> Vec<Trajectory> {
        let model = &self.model;
        let params = &self.learner.params;
        let stat = &self.learner.obs_stat;
        let cfg = &self.config;
        let tasks = &self.tasks;
        let iteration = self.learner.iteration;
        let seed = self.learner.seed;
        let log_std: Vec<f32> = model.log_std(params).to_vec();
        let od = model.spec.obs_dim();
        let a_dim = model.spec.joints;
        // The parameters are fixed for the whole rollout: transpose the weights once, not
        // on every forward pass (the same numbers), and build the normaliser once.
        let wt = model.transposed(params);
        let obs_norm = obs_normaliser(stat, cfg.obs_clip);
        let chunks = self.batch.par_chunks(|chunk: &mut [Slot]| {
            let mut pool = Pool::default();
            let mut out = Vec::with_capacity(chunk.len());
            for slot in chunk.iter_mut() {
                let task = &tasks[slot.index];
                let mut rng = rand::rngs::SmallRng::seed_from_u64(env_seed(
                    seed ^ iteration.wrapping_mul(0xA24B_AED4_963E_E407),
                    slot.index,
                ));
                let mut tr = Trajectory::default();
                let mut norm = vec![0.0f32; od];
                // The policy and value of a raw observation (normalised into `norm`).
                let evaluate = |raw: &[f64],
                                norm: &mut [f32],
                                pool: &mut Pool<f32>|
                 -> Cache<f32> {
                    apply_norm(&obs_norm, raw, norm);
                    model.forward_with(params, Some(&wt), norm, &[task.robot], &[task.ground], pool)
                };
                for _ in 0..cfg.num_steps {
                    let c = evaluate(&slot.obs, &mut norm, &mut pool);
                    let action: Vec<f32> = (0..a_dim)
                        .map(|k| {
                            let eps: f32 = standard_normal(&mut rng);
                            c.mean[k] + log_std[k].exp() * eps
                        })
                        .collect();
                    let mut lp = [0.0f32];
                    nn::gaussian_log_prob(&c.mean, &log_std, &action, a_dim, &mut lp);
                    tr.raw_obs.push(slot.obs.clone());
                    tr.obs.extend_from_slice(&norm);
                    tr.actions.extend_from_slice(&action);
                    tr.logp.push(lp[0]);
                    tr.values.push(c.value[0]);
                    c.recycle(&mut pool);
                    let a64: Vec<f64> = action.iter().map(|&a| a as f64).collect();
                    let step = match slot.step(&a64) {
                        Ok(s) => s,
                        Err(_) => break,
                    };
                    tr.rewards.push(step.info.reward);
                    tr.terminal.push(step.info.terminated);
                    let mut boot = 0.0;
                    if step.info.truncated {
                        let c = evaluate(&step.obs, &mut norm, &mut pool);
                        boot = c.value[0] as f64;
                        c.recycle(&mut pool);
                    }
                    tr.bootstrap.push(boot);
                    if let Some((ret, len, _)) = step.finished {
                        tr.finished.push((ret, len));
                    }
                }
                let c = evaluate(&slot.obs, &mut norm, &mut pool);
                tr.last_value = c.value[0];
                c.recycle(&mut pool);
                out.push(tr);
            }
            out
        });
        chunks.into_iter().flatten().collect()
    }

    /// One iteration: rollout, normaliser updates, GAE, and `update_epochs` epochs of
    /// minibatch updates.
    pub fn iterate(&mut self) -> Metrics {
        let cfg = self.config.clone();
        let t0 = std::time::Instant::now();
        let mut trajs = self.rollout();
        let rollout_s = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let worlds = trajs.len();
        let steps = cfg.num_steps;

        // Reward scaling: discounted return statistics, updated in world order, then each
        // reward divided by the return's standard deviation and clipped.
        let mut ret_rows = Vec::with_capacity(worlds * steps);
        for (w, tr) in trajs.iter().enumerate() {
            let mut ret = self.learner.returns[w];
            for (k, &r) in tr.rewards.iter().enumerate() {
                ret = ret * cfg.gamma + r;
                ret_rows.push(vec![ret]);
                if tr.terminal[k] || tr.bootstrap[k] != 0.0 {
                    ret = 0.0;
                }
            }
            self.learner.returns[w] = ret;
        }
        self.learner.ret_stat.update(&ret_rows);
        let rscale = 1.0 / (self.learner.ret_stat.var[0] + 1e-8).sqrt();
        // Observation statistics from this rollout (used from the next one on).
        let rows: Vec<Vec<f64>> = trajs
            .iter()
            .flat_map(|t| t.raw_obs.iter().cloned())
            .collect();
        if !self.freeze_obs_norm {
            self.learner.obs_stat.update(&rows);
        }

        // 2. GAE(λ) per world.
        let mut adv = vec![0.0f32; worlds * steps];
        let mut target = vec![0.0f32; worlds * steps];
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

        // Flatten.
        let od = self.model.spec.obs_dim();
        let a_dim = self.model.spec.joints;
        let total = worlds * steps;
        let mut obs = Vec::with_capacity(total * od);
        let mut act = Vec::with_capacity(total * a_dim);
        let mut logp = Vec::with_capacity(total);
        let mut vals = Vec::with_capacity(total);
        let mut robot = Vec::with_capacity(total);
        let mut ground = Vec::with_capacity(total);
        for (w, tr) in trajs.iter().enumerate() {
            obs.extend_from_slice(&tr.obs);
            act.extend_from_slice(&tr.actions);
            logp.extend_from_slice(&tr.logp);
            vals.extend_from_slice(&tr.values);
            robot.extend(std::iter::repeat_n(self.tasks[w].robot, tr.rewards.len()));
            ground.extend(std::iter::repeat_n(self.tasks[w].ground, tr.rewards.len()));
        }
        let total = logp.len();

        // 3. The minibatch loop.
        let frac = 1.0 - self.learner.iteration as f64 / self.total_iterations as f64;
        let lr = if cfg.anneal_lr {
            cfg.learning_rate * frac.max(0.0)
        } else {
            cfg.learning_rate
        };
        let mb = (total / cfg.num_minibatches.max(1)).max(1);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(
            self.learner.seed ^ 0x5EED ^ self.learner.iteration,
        );
        // Every epoch's permutation first (the generator serves nothing else here), then
        // the minibatches in order.
        let perms: Vec<Vec<usize>> = (0..cfg.update_epochs)
            .map(|_| {
                let mut perm: Vec<usize> = (0..total).collect();
                for i in (1..total).rev() {
                    perm.swap(i, rng.random_range(0..=i));
                }
                perm
            })
            .collect();
        let minibatches: Vec<&[usize]> = perms.iter().flat_map(|p| p.chunks(mb)).collect();
        let samples = Flat {
            obs: &obs,
            act: &act,
            logp: &logp,
            vals: &vals,
            adv: &adv,
            target: &target,
            robot: &robot,
            ground: &ground,
        };
        let stats = self.minibatches(&minibatches, &samples, lr);
        let mut sums = [0.0f64; 5];
        for st in &stats {
            for (s, v) in sums.iter_mut().zip(st) {
                *s += v;
            }
        }
        let count = stats.len() as f64;
        let (var_y, var_res) = {
            let mean_t = target.iter().map(|&v| v as f64).sum::<f64>() / total.max(1) as f64;
            let vy = target
                .iter()
                .map(|&v| (v as f64 - mean_t).powi(2))
                .sum::<f64>();
            let vr = target
                .iter()
                .zip(&vals)
                .map(|(&t, &v)| (t as f64 - v as f64).powi(2))
                .sum::<f64>();
            (vy, vr)
        };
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
        self.learner.iteration += 1;
        self.learner.env_steps += total as u64;
        Metrics {
            iteration: self.learner.iteration,
            env_steps: self.learner.env_steps,
            policy_loss: sums[0] / count,
            value_loss: sums[1] / count,
            entropy: nn::gaussian_entropy(self.model.log_std(&self.learner.params)) as f64,
            approx_kl: sums[3] / count,
            clipfrac: sums[4] / count,
            explained_variance: if var_y > 0.0 {
                1.0 - var_res / var_y
            } else {
                f64::NAN
            },
            learning_rate: lr,
            episodes,
            rollout_s,
            update_s: t1.elapsed().as_secs_f64(),
        }
    }

    /// Losses and one Adam step per minibatch, in order; returns each one's (policy loss,
    /// value loss, 0, approx KL, clip fraction).
    ///
    /// A minibatch's gradient is the sum, in chunk order, of its fixed chunks'
    /// ([`chunks`]: at most two), so the numbers are the same on any thread count. With
    /// two or more threads, a helper thread computes every second chunk in lockstep with
    /// this one, and both then take the same Adam step, each on its own copy of the
    /// parameters and moments: no sleeping between minibatches (a minibatch is 30–600 µs of
    /// work, waking a parked worker costs tens of µs), and no parameter cache line written
    /// by one core while the other reads it (one core writing parameters the other had read
    /// made the step several times slower). Same code, same inputs: the copies stay equal.
    fn minibatches(&mut self, minibatches: &[&[usize]], s: &Flat<'_>, lr: f64) -> Vec<[f64; 5]> {
        let mut stats = Vec::with_capacity(minibatches.len());
        let (model, config, frozen) = (&self.model, &self.config, self.frozen.as_deref());
        let mut scratch = std::mem::take(&mut self.scratch);
        if rayon::current_num_threads() < 2 {
            let (mut grad, pool) = (Vec::new(), &mut scratch.pools[0]);
            for idx in minibatches {
                let parts: Vec<_> = chunks(idx)
                    .map(|ids| {
                        chunk_gradient(model, &self.learner.params, config, idx, ids, s, pool)
                    })
                    .collect();
                let second = parts.get(1).map_or(&[][..], |p| &p.0[..]);
                stats.push(chunk_stats(&parts[0].1, parts.get(1).map(|p| &p.1)));
                Self::adam_step(
                    &mut self.learner,
                    model,
                    config,
                    frozen,
                    (&parts[0].0, second),
                    lr,
                    &mut grad,
                );
                parts.into_iter().for_each(|p| pool.give(p.0));
            }
            self.scratch = scratch;
            return stats;
        }
        type Slot = std::sync::RwLock<Option<(Vec<f32>, [f64; 5])>>;
        type Half = std::sync::RwLock<Vec<f32>>;
        // slots[side][minibatch parity]: a side overwrites its slot of parity i % 2 only
        // after the partner has published minibatch i − 1, i.e. finished reading i − 2.
        let slots: [[Slot; 2]; 2] = Default::default();
        // Each side sums, clips and steps Adam over its half of the parameters only, then
        // takes the other half's new values from the partner's mailbox.
        let n = self.learner.params.len();
        let split = (n / 2) & !15;
        let halves = [0..split, split..n];
        let [s0, s1] = std::mem::take(&mut scratch.summed);
        let summed: [Half; 2] = [s0.into(), s1.into()]; // each half of the summed gradient
        let [m0, m1] = std::mem::take(&mut scratch.mailbox);
        let mailbox: [Half; 2] = [m0.into(), m1.into()]; // each half's new parameters
        let estimates = [AtomicU64::new(0), AtomicU64::new(0)];
        // Phases: part published, gradient half summed, parameter half stepped.
        let ready: [[Flag; 2]; 3] = Default::default();
        let ls = model.layout_log_std();
        let log_std = ls..ls + model.spec.joints;
        // The helper's copy: only the parameters, the moments and the step count are read.
        let mut mirror = scratch
            .mirror
            .take()
            .unwrap_or_else(|| self.learner.clone());
        mirror.params.clone_from(&self.learner.params);
        mirror.m.clone_from(&self.learner.m);
        mirror.v.clone_from(&self.learner.v);
        mirror.t = self.learner.t;
        let [mut pool0, mut pool1] = std::mem::take(&mut scratch.pools);
        let timed = self.phase_times.is_some();
        let run = |side: usize,
                   l: &mut Learner,
                   mut stats: Option<&mut Vec<[f64; 5]>>,
                   pool: &mut Pool<f32>| {
            let mut laps = Laps::new(timed);
            // Releases the partner if this side stops early, a panic included.
            let guards = [
                ready[0][side].stop_guard(),
                ready[1][side].stop_guard(),
                ready[2][side].stop_guard(),
            ];
            let (mine, theirs) = (halves[side].clone(), halves[1 - side].clone());
            for (i, idx) in minibatches.iter().enumerate() {
                let mut slot = slots[side][i % 2]
                    .write()
                    .unwrap_or_else(|e| e.into_inner());
                if let Some((old, _)) = slot.take() {
                    pool.give(old);
                }
                *slot = chunks(idx)
                    .nth(side)
                    .map(|ids| chunk_gradient(model, &l.params, config, idx, ids, s, pool));
                drop(slot);
                laps.lap(0);
                ready[0][side].set(i + 1);
                if !ready[0][1 - side].wait_past(i) {
                    return laps.seconds; // the partner stopped; its panic surfaces below
                }
                laps.lap(1);
                {
                    let first = slots[0][i % 2].read().unwrap_or_else(|e| e.into_inner());
                    let second = slots[1][i % 2].read().unwrap_or_else(|e| e.into_inner());
                    let Some(first) = first.as_ref() else {
                        return laps.seconds; // the partner failed before its chunk
                    };
                    if let Some(stats) = stats.as_deref_mut() {
                        stats.push(chunk_stats(&first.1, second.as_ref().map(|p| &p.1)));
                    }
                    let second = second.as_ref().map_or(&[][..], |p| &p.0[mine.clone()]);
                    let mut g = summed[side].write().unwrap_or_else(|e| e.into_inner());
                    let estimate = Self::sum_gradient(
                        config,
                        frozen.map(|f| &f[mine.clone()]),
                        (&first.0[mine.clone()], second),
                        shifted(&log_std, &mine),
                        &mut g,
                    );
                    estimates[side].store(estimate.to_bits(), Ordering::Relaxed);
                }
                laps.lap(2);
                ready[1][side].set(i + 1);
                if !ready[1][1 - side].wait_past(i) {
                    return laps.seconds;
                }
                laps.lap(3);
                // Both sides add the two estimates in the same order: the same factor.
                let estimate = f64::from_bits(estimates[0].load(Ordering::Relaxed))
                    + f64::from_bits(estimates[1].load(Ordering::Relaxed));
                let scale = wide::certified_clip_factor(estimate, n, config.max_grad_norm)
                    .unwrap_or_else(|| {
                        let (a, b) = (summed[0].read(), summed[1].read());
                        let (a, b) = (
                            a.unwrap_or_else(|e| e.into_inner()),
                            b.unwrap_or_else(|e| e.into_inner()),
                        );
                        wide::exact_clip_factor(a.iter().chain(b.iter()), config.max_grad_norm)
                    });
                {
                    let g = summed[side].read().unwrap_or_else(|e| e.into_inner());
                    Self::adam_on(l, mine.clone(), &g, scale, lr);
                    let mut out = mailbox[side].write().unwrap_or_else(|e| e.into_inner());
                    out.clear();
                    out.extend_from_slice(&l.params[mine.clone()]);
                }
                laps.lap(4);
                ready[2][side].set(i + 1);
                if !ready[2][1 - side].wait_past(i) {
                    return laps.seconds;
                }
                laps.lap(5);
                let other = mailbox[1 - side].read().unwrap_or_else(|e| e.into_inner());
                l.params[theirs.clone()].copy_from_slice(&other);
                drop(other);
                laps.lap(6);
            }
            // Done: the partner may still be waiting for this side's last counters, which
            // must stay as they are (a "stopped" here would cut the partner's last step).
            for g in guards {
                g.finished();
            }
            laps.seconds
        };
        let seconds = std::thread::scope(|scope| {
            let helper = scope.spawn(|| run(1, &mut mirror, None, &mut pool1));
            let main = run(0, &mut self.learner, Some(&mut stats), &mut pool0);
            let helper = helper
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            [main, helper]
        });
        if let Some(t) = self.phase_times.as_mut() {
            t.minibatches += minibatches.len();
            for (acc, side) in t.seconds.iter_mut().zip(seconds) {
                for (a, v) in acc.iter_mut().zip(side) {
                    *a += v;
                }
            }
        }
        assert_eq!(
            stats.len(),
            minibatches.len(),
            "the update's helper thread stopped early"
        );
        // This side's Adam moments cover its half; the helper's, the other.
        let other = halves[1].clone();
        self.learner.m[other.clone()].copy_from_slice(&mirror.m[other.clone()]);
        self.learner.v[other.clone()].copy_from_slice(&mirror.v[other]);
        debug_assert!(
            mirror
                .params
                .iter()
                .zip(&self.learner.params)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "the two threads' parameter copies diverged"
        );
        // Everything back for the next iteration.
        for (side, pool) in [&mut pool0, &mut pool1].into_iter().enumerate() {
            for slot in &slots[side] {
                if let Some((v, _)) = slot.write().unwrap_or_else(|e| e.into_inner()).take() {
                    pool.give(v);
                }
            }
        }
        let unlock = |h: Half| h.into_inner().unwrap_or_else(|e| e.into_inner());
        let [s0, s1] = summed;
        let [m0, m1] = mailbox;
        self.scratch = UpdateScratch {
            pools: [pool0, pool1],
            summed: [unlock(s0), unlock(s1)],
            mailbox: [unlock(m0), unlock(m1)],
            mirror: Some(mirror),
        };
        stats
    }

    /// Sums the chunks' gradients (in order; `second` is empty for a one-chunk minibatch)
    /// into `grad`, adds the entropy bonus, zeroes frozen parameters' gradients, clips the
    /// global norm and takes one Adam step.
    #[allow(clippy::too_many_arguments)]
    fn adam_step(
        l: &mut Learner,
        model: &Model,
        cfg: &PpoConfig,
        frozen: Option<&[bool]>,
        parts: (&[f32], &[f32]),
        lr: f64,
        grad: &mut Vec<f32>,
    ) {
        let ls = model.layout_log_std();
        let estimate = Self::sum_gradient(cfg, frozen, parts, ls..ls + model.spec.joints, grad);
        let scale = wide::clip_factor_with(grad, estimate, cfg.max_grad_norm);
        let all = 0..l.params.len();
        Self::adam_on(l, all, grad, scale, lr);
    }

    /// A stretch of the summed gradient: `grad = (0 + first) + second` (`second` empty for
    /// a one-chunk minibatch), the entropy bonus on the log-stds in `log_std` (indices into
    /// the stretch), frozen parameters zeroed; returns the estimate of its `Σ g²`.
    fn sum_gradient(
        cfg: &PpoConfig,
        frozen: Option<&[bool]>,
        (first, second): (&[f32], &[f32]),
        log_std: std::ops::Range<usize>,
        grad: &mut Vec<f32>,
    ) -> f64 {
        // Every element is written by the sum: no zeroing.
        grad.resize(first.len(), 0.0);
        // Entropy bonus: −ent_coef · Σ (const + log σ) ⇒ −ent_coef per log σ.
        let ent = cfg.ent_coef as f32;
        match frozen {
            // The usual case: sum, bonus and the norm's estimate in one pass.
            None => wide::sum_parts_squares(first, second, grad, (log_std.start, log_std.end), ent),
            Some(frozen) => {
                wide::sum_parts(first, second, grad);
                for gi in &mut grad[log_std] {
                    *gi -= ent;
                }
                for (g, &f) in grad.iter_mut().zip(frozen) {
                    if f {
                        *g = 0.0;
                    }
                }
                wide::sum_squares_8(grad)
            }
        }
    }

    /// One Adam step (ε 1e-5 as CleanRL's) on the parameters in `range`, with their summed
    /// gradient `grad` scaled by the global-norm clip's factor `scale` (if it applies).
    fn adam_on(
        l: &mut Learner,
        range: std::ops::Range<usize>,
        grad: &[f32],
        scale: Option<f32>,
        lr: f64,
    ) {
        l.t += 1;
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-5f64);
        let bc1 = 1.0 - b1.powi(l.t as i32);
        let bc2 = 1.0 - b2.powi(l.t as i32);
        let step = (lr * bc2.sqrt() / bc1) as f32;
        wide::adam(
            &mut l.params[range.clone()],
            &mut l.m[range.clone()],
            &mut l.v[range],
            grad,
            scale,
            b1 as f32,
            b2 as f32,
            step,
            eps as f32,
        );
    }
}

/// The flattened rollout the minibatches index into.
pub struct Flat<'a> {
    /// Raw observations `[n × obs]` (normalised at collection).
    pub obs: &'a [f32],
    /// Actions `[n × joints]`.
    pub act: &'a [f32],
    /// Log-probabilities at collection.
    pub logp: &'a [f32],
    /// Values at collection.
    pub vals: &'a [f32],
    /// GAE advantages.
    pub adv: &'a [f32],
    /// Value targets.
    pub target: &'a [f32],
    /// Robot row per sample.
    pub robot: &'a [usize],
    /// Ground row per sample.
    pub ground: &'a [usize],
}

/// A minibatch's fixed chunks (not one per thread, so that the summed gradient is the same
/// on any thread count): two halves of at least 32 samples, or one.
fn chunks(idx: &[usize]) -> std::slice::Chunks<'_, usize> {
    idx.chunks(idx.len().div_ceil(2).max(32))
}

/// The loss statistics and gradient of one chunk `ids` of the minibatch `idx` (whose
/// advantages are normalised over the whole minibatch).
fn chunk_gradient(
    model: &Model,
    p: &[f32],
    cfg: &PpoConfig,
    idx: &[usize],
    ids: &[usize],
    s: &Flat<'_>,
    pool: &mut Pool<f32>,
) -> (Vec<f32>, [f64; 5]) {
    let od = model.spec.obs_dim();
    let a_dim = model.spec.joints;
    // Advantage normalisation over the minibatch.
    let (am, asd) = if cfg.norm_adv && idx.len() > 1 {
        let m = idx.iter().map(|&i| s.adv[i] as f64).sum::<f64>() / idx.len() as f64;
        let v = idx
            .iter()
            .map(|&i| (s.adv[i] as f64 - m).powi(2))
            .sum::<f64>()
            / (idx.len() - 1) as f64;
        (m as f32, (v.sqrt() + 1e-8) as f32)
    } else {
        (0.0, 1.0)
    };
    let consts = LossConsts {
        clip: cfg.clip_coef,
        vf_coef: cfg.vf_coef,
        clip_vloss: cfg.clip_vloss,
        n: idx.len(),
    };
    let mut smp = Samples::default();
    for &i in ids {
        smp.obs.extend_from_slice(&s.obs[i * od..(i + 1) * od]);
        smp.act
            .extend_from_slice(&s.act[i * a_dim..(i + 1) * a_dim]);
        smp.robot.push(s.robot[i]);
        smp.ground.push(s.ground[i]);
        smp.old_logp.push(s.logp[i]);
        smp.adv.push((s.adv[i] - am) / asd);
        smp.target.push(s.target[i]);
        smp.old_value.push(s.vals[i]);
    }
    let (_, st, grad) = ppo_loss_in(model, p, &smp, &consts, 0.0, pool);
    (grad, st)
}

/// The part of `r` inside `within`, as indices relative to `within`'s start.
fn shifted(r: &std::ops::Range<usize>, within: &std::ops::Range<usize>) -> std::ops::Range<usize> {
    let (lo, hi) = (r.start.max(within.start), r.end.min(within.end));
    if lo >= hi {
        0..0
    } else {
        lo - within.start..hi - within.start
    }
}

/// A minibatch's statistics: its chunks', summed in chunk order.
fn chunk_stats(first: &[f64; 5], second: Option<&[f64; 5]>) -> [f64; 5] {
    let mut st = [0.0f64; 5];
    for part in std::iter::once(first).chain(second) {
        for (a, b) in st.iter_mut().zip(part) {
            *a += *b;
        }
    }
    st
}

/// A counter one thread raises and the other spin-waits on.
#[derive(Default)]
struct Flag(std::sync::atomic::AtomicUsize);

impl Flag {
    /// Raises the counter to `v` (publishing everything written before).
    fn set(&self, v: usize) {
        self.0.store(v, std::sync::atomic::Ordering::Release);
    }

    /// Waits until the counter passes `i`; `false` if it was raised by a [`StopGuard`]
    /// (the other side stopped early).
    fn wait_past(&self, i: usize) -> bool {
        let mut spins = 0u32;
        loop {
            let v = self.0.load(std::sync::atomic::Ordering::Acquire);
            if v > i {
                return v != usize::MAX;
            }
            // Spin for ~a millisecond, then give the core away (an oversubscribed machine).
            if spins < 1 << 14 {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }

    /// A guard that raises the counter to "stopped" if dropped before
    /// [`StopGuard::finished`]: an early return or a panic never leaves the partner waiting.
    fn stop_guard(&self) -> StopGuard<'_> {
        StopGuard(Some(self))
    }
}

/// See [`Flag::stop_guard`].
struct StopGuard<'f>(Option<&'f Flag>);

impl StopGuard<'_> {
    /// The side completed: leave the counter as it is.
    fn finished(mut self) {
        self.0 = None;
    }
}

impl Drop for StopGuard<'_> {
    fn drop(&mut self) {
        if let Some(flag) = self.0 {
            flag.set(usize::MAX);
        }
    }
}

/// One chunk of a minibatch (advantages already normalised).
#[derive(Clone, Debug, Default)]
pub struct Samples<R> {
    /// Normalised observations `[n × obs]`.
    pub obs: Vec<R>,
    /// Actions taken `[n × joints]`.
    pub act: Vec<R>,
    /// Robot rows.
    pub robot: Vec<usize>,
    /// Ground rows.
    pub ground: Vec<usize>,
    /// Log-probabilities at collection.
    pub old_logp: Vec<R>,
    /// Advantages.
    pub adv: Vec<R>,
    /// Value targets (returns).
    pub target: Vec<R>,
    /// Values at collection.
    pub old_value: Vec<R>,
}

/// The loss's constants.
#[derive(Clone, Copy, Debug)]
pub struct LossConsts {
    /// Surrogate (and value) clip ε.
    pub clip: f64,
    /// Value loss weight.
    pub vf_coef: f64,
    /// Clip the value loss.
    pub clip_vloss: bool,
    /// Minibatch size (the means divide by it, whatever the chunk).
    pub n: usize,
}

/// PPO's loss on `s` and its gradient with respect to every parameter:
/// `L = mean(max(−A·r, −A·clip(r, 1±ε))) + c_v · ½·mean(max((v − R)², (v_clip − R)²)) − c_e · H`,
/// `r = exp(log π − log π_old)`. Returns (L, [policy loss, value loss, 0, approx KL, clip
/// fraction], ∇L). `ent_coef` weighs the entropy of the state-independent Gaussian.
#[cfg(test)]
pub fn ppo_loss<R: crate::nn::Real>(
    model: &Model,
    p: &[R],
    s: &Samples<R>,
    k: &LossConsts,
    ent_coef: f64,
) -> (f64, [f64; 5], Vec<R>) {
    ppo_loss_in(model, p, s, k, ent_coef, &mut Pool::default())
}

/// [`ppo_loss`] with the passes' buffers (and the returned gradient) from `pool`.
pub fn ppo_loss_in<R: crate::nn::Real>(
    model: &Model,
    p: &[R],
    s: &Samples<R>,
    k: &LossConsts,
    ent_coef: f64,
    pool: &mut Pool<R>,
) -> (f64, [f64; 5], Vec<R>) {
    let a_dim = model.spec.joints;
    let b = s.robot.len();
    let n = R::of(k.n as f64);
    let clip = R::of(k.clip);
    let log_std: Vec<R> = model.log_std(p).to_vec();
    let c = model.forward_in(p, &s.obs, &s.robot, &s.ground, pool);
    let mut newlp = vec![R::ZERO; b];
    nn::gaussian_log_prob(&c.mean, &log_std, &s.act, a_dim, &mut newlp);
    let mut w = vec![R::ZERO; b];
    let mut dv = vec![R::ZERO; b];
    let mut st = [0.0f64; 5];
    let vf = R::of(k.vf_coef);
    let half = R::of(0.5);
    let clamp = |x: R, lo: R, hi: R| {
        if x < lo {
            lo
        } else if x > hi {
            hi
        } else {
            x
        }
    };
    for i in 0..b {
        let ratio = (newlp[i] - s.old_logp[i]).exp();
        let av = s.adv[i];
        let (u1, u2) = (
            -av * ratio,
            -av * clamp(ratio, R::ONE - clip, R::ONE + clip),
        );
        st[0] += (if u1 >= u2 { u1 } else { u2 }).f64() / k.n as f64;
        // d/dlogp of max(u1, u2): the unclipped branch is active when u1 ≥ u2.
        w[i] = if u1 >= u2 { -av * ratio / n } else { R::ZERO };
        st[3] += ((ratio - R::ONE) - (newlp[i] - s.old_logp[i])).f64() / k.n as f64;
        st[4] += ((ratio - R::ONE).f64().abs() > k.clip) as u8 as f64 / k.n as f64;
        let v = c.value[i];
        let (vt, vo) = (s.target[i], s.old_value[i]);
        if k.clip_vloss {
            let vc = vo + clamp(v - vo, -clip, clip);
            let (l1, l2) = ((v - vt) * (v - vt), (vc - vt) * (vc - vt));
            st[1] += (half * if l1 >= l2 { l1 } else { l2 }).f64() / k.n as f64;
            let inside = (v - vo).f64().abs() < k.clip;
            dv[i] = if l1 >= l2 {
                vf * (v - vt) / n
            } else if inside {
                vf * (vc - vt) / n
            } else {
                R::ZERO
            };
        } else {
            st[1] += (half * (v - vt) * (v - vt)).f64() / k.n as f64;
            dv[i] = vf * (v - vt) / n;
        }
    }
    let mut grad = pool.zeroed(p.len());
    let mut dmean = vec![R::ZERO; b * a_dim];
    let mut dls = vec![R::ZERO; a_dim];
    nn::gaussian_log_prob_backward(&c.mean, &log_std, &s.act, a_dim, &w, &mut dmean, &mut dls);
    model.backward_in(p, &c, &dmean, &dv, &mut grad, pool);
    c.recycle(pool);
    let ls = model.layout_log_std();
    for (gi, d) in grad[ls..ls + a_dim].iter_mut().zip(&dls) {
        *gi += *d - R::of(ent_coef);
    }
    let entropy = nn::gaussian_entropy(&log_std).f64();
    let loss = st[0] + k.vf_coef * st[1] - ent_coef * entropy;
    (loss, st, grad)
}

/// A standard normal draw (Box–Muller), deterministic per RNG.
fn standard_normal(rng: &mut rand::rngs::SmallRng) -> f32 {
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use strider_runtime::blob::ModelKind;

    /// One PPO iteration (rollout and 320 minibatch steps) from the same start, on one
    /// thread (sequential path) and on two (the lockstep helper, both Adam copies): the
    /// same parameters, Adam moments and losses, bit for bit. A minibatch count that leaves
    /// a last one-chunk minibatch (2040 = 31 × 64 + 56, 56 = 32 + 24) is part of it.
    /// `iterations` PPO iterations of a fresh learner for `cfg` on `threads` threads: the
    /// learner and the last iteration's metrics.
    fn iterate_on(
        threads: usize,
        cfg: &crate::train::TrainConfig,
        iterations: usize,
    ) -> (Learner, Metrics) {
        let (learner, metrics, _) = iterate_timed(threads, cfg, iterations);
        (learner, metrics)
    }

    /// [`iterate_on`] with the update's phases timed (two or more threads).
    fn iterate_timed(
        threads: usize,
        cfg: &crate::train::TrainConfig,
        iterations: usize,
    ) -> (Learner, Metrics, Option<PhaseTimes>) {
        let s = crate::train::setup(cfg).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut ppo = crate::train::fresh_learner(&s, cfg);
            ppo.phase_times = (threads > 1).then(PhaseTimes::default);
            let mut last = None;
            for _ in 0..iterations {
                last = Some(ppo.iterate());
            }
            let times = ppo.phase_times;
            (ppo.learner, last.expect("at least one iteration"), times)
        })
    }

    /// Many tiny updates on two threads (one-chunk minibatches, so the helper has almost
    /// nothing to do and finishes first): every minibatch is taken, as on one thread. A
    /// helper that signalled "stopped" when it merely finished cut the last step short.
    #[test]
    fn lockstep_takes_every_minibatch_of_tiny_updates() {
        use crate::train::{Method, TrainConfig};
        for minibatches in [1, 2, 3] {
            let mut cfg = TrainConfig {
                method: Method::Mlp,
                seed: 2,
                ..TrainConfig::default()
            };
            cfg.tasks = vec!["hopper-00:concrete".into()];
            cfg.ppo.num_envs = 1;
            cfg.ppo.num_steps = 48;
            cfg.ppo.num_minibatches = minibatches;
            cfg.ppo.update_epochs = 2;
            cfg.steps = 48 * 40;
            let ((one, _), (two, _)) = (iterate_on(1, &cfg, 40), iterate_on(2, &cfg, 40));
            assert_eq!(one.t, two.t, "{minibatches} minibatches: Adam steps");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&one.params),
                bits(&two.params),
                "{minibatches} minibatches"
            );
        }
    }

    #[test]
    fn update_is_the_same_on_one_and_two_threads() {
        use crate::train::{Method, TrainConfig};
        let mut cfg = TrainConfig {
            method: Method::GnnEmbedding,
            seed: 4,
            ..TrainConfig::default()
        };
        cfg.ppo.num_envs = 20;
        cfg.ppo.num_steps = 102;
        cfg.net.hidden = 16;
        cfg.net.rounds = 2;
        cfg.net.head = vec![16];
        cfg.steps = 2040 * 2;
        // The two-thread run times its phases: the stopwatch must not change a bit.
        let run = |threads| {
            let (learner, m, times) = iterate_timed(threads, &cfg, 1);
            ((learner, m.policy_loss, m.value_loss, m.approx_kl), times)
        };
        let ((one, none), (two, times)) = (run(1), run(2));
        assert!(none.is_none(), "one thread has no lockstep to time");
        let times = times.expect("the two-thread update's phases");
        // 2040 samples in minibatches of 2040 / 32 = 63: 32 of them and one of 24, 10 epochs.
        assert_eq!(times.minibatches, 10 * 33, "every minibatch timed");
        for side in times.seconds {
            assert!(side.iter().all(|&s| s >= 0.0) && side[0] > 0.0, "{side:?}");
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one.0.params), bits(&two.0.params), "parameters");
        assert_eq!(bits(&one.0.m), bits(&two.0.m), "Adam first moments");
        assert_eq!(bits(&one.0.v), bits(&two.0.v), "Adam second moments");
        assert_eq!(one.0.t, two.0.t);
        assert_eq!(
            (one.1.to_bits(), one.2.to_bits(), one.3.to_bits()),
            (two.1.to_bits(), two.2.to_bits(), two.3.to_bits()),
            "losses"
        );
    }

    /// The whole PPO loss of GNN-embedding (clipped surrogate, clipped value loss, entropy)
    /// against central differences, in f64, away from the clip kinks.
    #[test]
    fn full_gnn_embedding_loss_gradient_matches_finite_differences() {
        let joints = 3;
        let spec = crate::model::tests::spec(ModelKind::GnnEmbedding);
        let m = Model::new(spec);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let mut p: Vec<f64> = m.init(2);
        p.iter_mut().for_each(|v| *v += rng.random_range(-0.2..0.2));
        let b = 6;
        let obs: Vec<f64> = (0..b * 11).map(|_| rng.random_range(-2.0..2.0)).collect();
        let robot: Vec<usize> = (0..b).map(|i| i % 3).collect();
        let ground: Vec<usize> = (0..b).map(|i| i % 2).collect();
        let c = m.forward(&p, &obs, &robot, &ground);
        let ls: Vec<f64> = m.log_std(&p).to_vec();
        let act: Vec<f64> = c
            .mean
            .iter()
            .enumerate()
            .map(|(i, &mu)| mu + ls[i % joints].exp() * rng.random_range(-1.0..1.0))
            .collect();
        let mut lp = vec![0.0; b];
        nn::gaussian_log_prob(&c.mean, &ls, &act, joints, &mut lp);
        // Old log-probs near the current ones (ratios inside the clip range, as at the first
        // epoch), values and targets away from the value-clip kink.
        let s = Samples {
            obs,
            act,
            robot,
            ground,
            old_logp: lp
                .iter()
                .map(|v| v + rng.random_range(-0.05..0.05))
                .collect(),
            adv: (0..b).map(|_| rng.random_range(-1.0..1.0)).collect(),
            target: c
                .value
                .iter()
                .map(|v| v + rng.random_range(0.5..1.0))
                .collect(),
            old_value: c.value.iter().map(|v| v - 0.01).collect(),
        };
        let k = LossConsts {
            clip: 0.2,
            vf_coef: 0.5,
            clip_vloss: true,
            n: b,
        };
        let (_, _, g) = ppo_loss(&m, &p, &s, &k, 0.01);
        let worst = crate::nn::worst_fd_error(&p, &g, 1e-4, &|q| ppo_loss(&m, q, &s, &k, 0.01).0);
        assert!(worst < 1e-5, "worst relative gradient error {worst}");
    }
}
