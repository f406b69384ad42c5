//! Step 3 of an iteration, the update: the minibatch loop, each minibatch's gradient as the
//! sum of its fixed chunks', the global-norm clip and Adam — on one thread, or on two in
//! lockstep ([`super::lockstep`]) with the same bits.

use super::lockstep::Flag;
use super::loss::{ppo_loss_in, LossConsts, Samples};
use super::{Held, Learner, Ppo, PpoConfig};
use crate::kernels::simd;
use crate::model::{BufferPool, Model};
use std::sync::atomic::{AtomicU64, Ordering};

/// Where a two-thread update's time goes, per side, summed over its minibatches.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseTimes {
    /// Minibatches timed.
    pub minibatches: usize,
    /// Per side, seconds in each of [`PHASES`].
    pub seconds: [[f64; PHASES.len()]; 2],
}

/// The phases of a minibatch on each side of the two-thread update (`Ppo::minibatches`):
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
pub(super) struct UpdateScratch {
    pools: [BufferPool<f32>; 2],
    summed: [Vec<f32>; 2],
    mailbox: [Vec<f32>; 2],
    mirror: Option<Learner>,
}

/// How the minibatch loop runs on a pool of two or more threads (the numbers are the same
/// either way).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum UpdatePath {
    /// Whichever measures faster, re-measured as the run goes ([`PathTimes`]).
    #[default]
    Auto,
    /// This thread alone.
    OneThread,
    /// This thread and a helper in lockstep.
    TwoThreads,
}

/// The measured update time of each path, for [`UpdatePath::Auto`]. The lockstep needs
/// both its threads on a core at once: beside another CPU-bound process a descheduled
/// partner stalls both, and one thread alone is faster. So the update takes the path that
/// measured faster and tries the other one every [`PathTimes::PROBE_EVERY`] iterations, as
/// the machine's load changes. Each iteration has the same minibatches: their times compare.
#[derive(Debug, Default)]
pub struct PathTimes {
    /// Seconds per iteration's update, one thread and two (a moving average).
    seconds: [Option<f64>; 2],
    /// Updates so far.
    updates: u64,
}

impl PathTimes {
    /// Iterations between two measurements of the slower path.
    pub const PROBE_EVERY: u64 = 16;

    /// Whether the next update runs on two threads.
    fn pick(&mut self) -> bool {
        self.updates += 1;
        match self.seconds {
            // Two threads first: the first update (paging the buffers in, not recorded) and
            // the first measured one; then one thread once.
            [_, None] => true,
            [None, _] => false,
            [Some(one), Some(two)] => {
                (two <= one) != self.updates.is_multiple_of(Self::PROBE_EVERY)
            }
        }
    }

    /// Records an update's wall time on its path.
    fn record(&mut self, two: bool, seconds: f64) {
        if self.updates <= 1 {
            return;
        }
        let slot = &mut self.seconds[usize::from(two)];
        *slot = Some(slot.map_or(seconds, |old| 0.5 * old + 0.5 * seconds));
    }

    /// The averaged seconds per update of one thread and of two, where measured.
    pub fn seconds(&self) -> [Option<f64>; 2] {
        self.seconds
    }
}

impl Ppo {
    /// Losses and one Adam step per minibatch, in order; returns each one's (policy loss,
    /// value loss, 0, approx KL, clip fraction).
    ///
    /// A minibatch's gradient is the sum, in chunk order, of its fixed chunks'
    /// ([`chunks`]: at most two), so the numbers are the same on any thread count. With
    /// two or more threads, a helper thread computes every second chunk in lockstep with
    /// this one, and both then take the same Adam step, each on its own copy of the
    /// parameters and moments: no sleeping between minibatches (a minibatch is 30–600 µs of
    /// work, waking a parked worker costs tens of µs), and no parameter cache line written
    /// by one core while the other reads it (one core writing parameters the other has read
    /// makes the step several times slower). Same code, same inputs: the copies stay equal.
    ///
    /// Which of the two runs on a pool of two or more threads is [`Ppo::update_path`]'s
    /// choice: by default the one measured faster ([`PathTimes`]).
    pub(super) fn minibatches(
        &mut self,
        minibatches: &[&[usize]],
        s: &Flat<'_>,
        lr: f64,
    ) -> Vec<[f64; 5]> {
        if rayon::current_num_threads() < 2 {
            return self.minibatches_one_thread(minibatches, s, lr);
        }
        let two = match self.update_path {
            UpdatePath::Auto => self.path_times.pick(),
            UpdatePath::OneThread => false,
            UpdatePath::TwoThreads => true,
        };
        let t = std::time::Instant::now();
        let stats = if two {
            self.minibatches_two_threads(minibatches, s, lr)
        } else {
            self.minibatches_one_thread(minibatches, s, lr)
        };
        self.path_times.record(two, t.elapsed().as_secs_f64());
        stats
    }

    /// [`Ppo::minibatches`] on this thread alone.
    fn minibatches_one_thread(
        &mut self,
        minibatches: &[&[usize]],
        s: &Flat<'_>,
        lr: f64,
    ) -> Vec<[f64; 5]> {
        let mut stats = Vec::with_capacity(minibatches.len());
        let (model, config, frozen) = (&self.model, &self.config, self.frozen.as_deref());
        let held = self.held.as_ref();
        let mut scratch = std::mem::take(&mut self.scratch);
        let (mut grad, pool) = (Vec::new(), &mut scratch.pools[0]);
        for idx in minibatches {
            let parts: Vec<_> = chunks(idx)
                .map(|ids| chunk_gradient(model, &self.learner.params, config, idx, ids, s, pool))
                .collect();
            let second = parts.get(1).map_or(&[][..], |p| &p.0[..]);
            stats.push(chunk_stats(&parts[0].1, parts.get(1).map(|p| &p.1)));
            Self::adam_step(
                &mut self.learner,
                model,
                config,
                (frozen, held),
                (&parts[0].0, second),
                lr,
                &mut grad,
            );
            parts.into_iter().for_each(|p| pool.give(p.0));
        }
        self.scratch = scratch;
        stats
    }

    /// [`Ppo::minibatches`] on this thread and a helper in lockstep ([`Lockstep`]).
    fn minibatches_two_threads(
        &mut self,
        minibatches: &[&[usize]],
        s: &Flat<'_>,
        lr: f64,
    ) -> Vec<[f64; 5]> {
        let mut stats = Vec::with_capacity(minibatches.len());
        let mut scratch = std::mem::take(&mut self.scratch);
        // Each side sums, clips and steps Adam over its half of the parameters only, then
        // takes the other half's new values from the partner's mailbox.
        let n = self.learner.params.len();
        let split = (n / 2) & !15;
        let [s0, s1] = std::mem::take(&mut scratch.summed);
        let [m0, m1] = std::mem::take(&mut scratch.mailbox);
        let ls = self.model.layout_log_std();
        let shared = Lockstep {
            model: &self.model,
            config: &self.config,
            frozen: self.frozen.as_deref(),
            held: self.held.as_ref(),
            minibatches,
            samples: s,
            lr,
            log_std: ls..ls + self.model.spec.joints,
            timed: self.phase_times.is_some(),
            halves: [0..split, split..n],
            slots: Default::default(),
            summed: [s0.into(), s1.into()],
            mailbox: [m0.into(), m1.into()],
            estimates: [AtomicU64::new(0), AtomicU64::new(0)],
            ready: Default::default(),
        };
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
        let seconds = std::thread::scope(|scope| {
            let helper = scope.spawn(|| shared.side(1, &mut mirror, None, &mut pool1));
            let main = shared.side(0, &mut self.learner, Some(&mut stats), &mut pool0);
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
        let other = shared.halves[1].clone();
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
        self.scratch = shared.into_scratch([pool0, pool1], mirror);
        stats
    }

    /// Sums the chunks' gradients (in order; `second` is empty for a one-chunk minibatch)
    /// into `grad`, adds the entropy bonus, zeroes frozen parameters' gradients, clips the
    /// global norm and takes one Adam step (held parameters put back after it).
    fn adam_step(
        l: &mut Learner,
        model: &Model,
        cfg: &PpoConfig,
        (frozen, held): (Option<&[bool]>, Option<&Held>),
        parts: (&[f32], &[f32]),
        lr: f64,
        grad: &mut Vec<f32>,
    ) {
        let ls = model.layout_log_std();
        let estimate = Self::sum_gradient(cfg, frozen, parts, ls..ls + model.spec.joints, grad);
        let scale = simd::clip_factor_with(grad, estimate, cfg.max_grad_norm);
        let all = 0..l.params.len();
        Self::adam_on(l, all, grad, scale, lr, held);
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
            None => simd::sum_parts_squares(first, second, grad, (log_std.start, log_std.end), ent),
            Some(frozen) => {
                simd::sum_parts(first, second, grad);
                for gi in &mut grad[log_std] {
                    *gi -= ent;
                }
                for (g, &f) in grad.iter_mut().zip(frozen) {
                    if f {
                        *g = 0.0;
                    }
                }
                simd::sum_squares_8(grad)
            }
        }
    }

    /// One Adam step (ε 1e-5 as CleanRL's) on the parameters in `range`, with their summed
    /// gradient `grad` scaled by the global-norm clip's factor `scale` (if it applies); the
    /// `held` parameters' moments move, the parameters are put back.
    fn adam_on(
        l: &mut Learner,
        range: std::ops::Range<usize>,
        grad: &[f32],
        scale: Option<f32>,
        lr: f64,
        held: Option<&Held>,
    ) {
        l.t += 1;
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-5f64);
        let bc1 = 1.0 - b1.powi(l.t as i32);
        let bc2 = 1.0 - b2.powi(l.t as i32);
        let step = (lr * bc2.sqrt() / bc1) as f32;
        simd::adam(
            &mut l.params[range.clone()],
            &mut l.m[range.clone()],
            &mut l.v[range.clone()],
            grad,
            scale,
            b1 as f32,
            b2 as f32,
            step,
            eps as f32,
        );
        if let Some(h) = held {
            h.restore(&mut l.params, range);
        }
    }
}

/// The joint update of several skeletons' learners over one shared parameter vector
/// (`SkeletonUpdate::Joint`): Adam step `j` follows the mean gradient over minibatch `j` of
/// every part (`minibatches[k][j]` indexes part `k`'s `samples[k]`), each part's gradient
/// weighted by its minibatch's share of the samples. The shared state lives in `parts[0]`'s
/// learner. Returns each part's per-minibatch statistics. On a pool of two or more threads
/// the parts' gradients are computed side by side; they are summed in part order either way,
/// so the bits do not depend on the pool.
pub(super) fn joint_minibatches(
    parts: &mut [Ppo],
    minibatches: &[Vec<&[usize]>],
    samples: &[Flat<'_>],
    lr: f64,
) -> Vec<Vec<[f64; 5]>> {
    use rayon::prelude::*;
    let steps = minibatches.first().map_or(0, Vec::len);
    assert!(
        minibatches.iter().all(|m| m.len() == steps),
        "the skeletons' minibatch counts differ"
    );
    let mut stats = vec![Vec::with_capacity(steps); parts.len()];
    let mut pools: Vec<BufferPool<f32>> = parts
        .iter_mut()
        .map(|p| std::mem::take(&mut p.scratch.pools[0]))
        .collect();
    let parallel = rayon::current_num_threads() >= 2;
    let mut grad = Vec::new();
    for j in 0..steps {
        let total: usize = minibatches.iter().map(|m| m[j].len()).sum();
        let params = &parts[0].learner.params;
        let part = |(k, pool): (usize, &mut BufferPool<f32>)| {
            part_gradient(&parts[k], params, minibatches[k][j], &samples[k], pool)
        };
        let grads: Vec<Option<(Vec<f32>, [f64; 5])>> = if parallel {
            pools.par_iter_mut().enumerate().map(part).collect()
        } else {
            pools.iter_mut().enumerate().map(part).collect()
        };
        grad.clear();
        grad.resize(parts[0].learner.params.len(), 0.0);
        for (k, (g, st)) in grads
            .into_iter()
            .enumerate()
            .filter_map(|(k, g)| Some((k, g?)))
        {
            let w = minibatches[k][j].len() as f32 / total as f32;
            grad.iter_mut().zip(&g).for_each(|(a, x)| *a += w * x);
            stats[k].push(st);
            pools[k].give(g);
        }
        if total == 0 {
            continue;
        }
        let estimate = simd::sum_squares_8(&grad);
        let scale = simd::clip_factor_with(&grad, estimate, parts[0].config.max_grad_norm);
        let all = 0..grad.len();
        let first = &mut parts[0];
        Ppo::adam_on(
            &mut first.learner,
            all,
            &grad,
            scale,
            lr,
            first.held.as_ref(),
        );
    }
    for (p, pool) in parts.iter_mut().zip(pools) {
        p.scratch.pools[0] = pool;
    }
    stats
}

/// One part's gradient over its minibatch `idx` (the sum of its chunks', the entropy bonus
/// on its log-stds, its frozen parameters zeroed) and the minibatch's statistics; none for
/// an empty minibatch.
fn part_gradient(
    part: &Ppo,
    params: &[f32],
    idx: &[usize],
    samples: &Flat<'_>,
    pool: &mut BufferPool<f32>,
) -> Option<(Vec<f32>, [f64; 5])> {
    if idx.is_empty() {
        return None;
    }
    let chunk_grads: Vec<_> = chunks(idx)
        .map(|ids| chunk_gradient(&part.model, params, &part.config, idx, ids, samples, pool))
        .collect();
    let st = chunk_stats(&chunk_grads[0].1, chunk_grads.get(1).map(|c| &c.1));
    let second = chunk_grads.get(1).map_or(&[][..], |c| &c.0[..]);
    let ls = part.model.layout_log_std();
    let frozen = part.frozen.as_deref();
    let mut g = pool.take(params.len());
    Ppo::sum_gradient(
        &part.config,
        frozen,
        (&chunk_grads[0].0, second),
        ls..ls + part.model.spec.joints,
        &mut g,
    );
    chunk_grads.into_iter().for_each(|c| pool.give(c.0));
    Some((g, st))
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
    /// The teachers' actions `[n × joints]` (empty: no distillation term).
    pub teacher: &'a [f32],
    /// Each sample's distillation weight (with `teacher`).
    pub teacher_weight: &'a [f32],
    /// Whether PPO's surrogate trains the policy (off while pretraining on teachers).
    pub surrogate: bool,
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
    pool: &mut BufferPool<f32>,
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
        surrogate: s.surrogate,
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
        if !s.teacher.is_empty() {
            smp.teacher
                .extend_from_slice(&s.teacher[i * a_dim..(i + 1) * a_dim]);
            smp.teacher_weight.push(s.teacher_weight[i]);
        }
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

/// A two-thread update's shared state: what both sides read, and their handshake.
struct Lockstep<'a> {
    model: &'a Model,
    config: &'a PpoConfig,
    frozen: Option<&'a [bool]>,
    held: Option<&'a Held>,
    minibatches: &'a [&'a [usize]],
    samples: &'a Flat<'a>,
    lr: f64,
    log_std: std::ops::Range<usize>,
    timed: bool,
    /// Each side's half of the parameters.
    halves: [std::ops::Range<usize>; 2],
    /// `slots[side][minibatch parity]`: a side overwrites its slot of parity i % 2 only
    /// after the partner has published minibatch i − 1, i.e. finished reading i − 2.
    slots: [[ChunkSlot; 2]; 2],
    /// Each half of the summed gradient.
    summed: [Half; 2],
    /// Each half's new parameters.
    mailbox: [Half; 2],
    /// Each half's estimate of its `Σ g²`.
    estimates: [AtomicU64; 2],
    /// Phases: part published, gradient half summed, parameter half stepped.
    ready: [[Flag; 2]; 3],
}

/// A side's chunk gradient and statistics for one minibatch.
type ChunkSlot = std::sync::RwLock<Option<(Vec<f32>, [f64; 5])>>;
/// Half of the parameters' worth of floats, written by one side and read by the other.
type Half = std::sync::RwLock<Vec<f32>>;

impl Lockstep<'_> {
    /// One side's whole update on its learner copy `l` (side 0 also collects the
    /// minibatches' statistics); returns its seconds per phase ([`PHASES`], zeros untimed).
    /// Stops early, releasing the partner, if the partner stopped.
    fn side(
        &self,
        side: usize,
        l: &mut Learner,
        mut stats: Option<&mut Vec<[f64; 5]>>,
        pool: &mut BufferPool<f32>,
    ) -> [f64; PHASES.len()] {
        let (model, config, s) = (self.model, self.config, self.samples);
        let (ready, slots) = (&self.ready, &self.slots);
        let n = l.params.len();
        let mut laps = Laps::new(self.timed);
        // Releases the partner if this side stops early, a panic included.
        let guards = [
            ready[0][side].stop_guard(),
            ready[1][side].stop_guard(),
            ready[2][side].stop_guard(),
        ];
        let (mine, theirs) = (self.halves[side].clone(), self.halves[1 - side].clone());
        for (i, idx) in self.minibatches.iter().enumerate() {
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
                let mut g = self.summed[side].write().unwrap_or_else(|e| e.into_inner());
                let estimate = Ppo::sum_gradient(
                    config,
                    self.frozen.map(|f| &f[mine.clone()]),
                    (&first.0[mine.clone()], second),
                    shifted(&self.log_std, &mine),
                    &mut g,
                );
                self.estimates[side].store(estimate.to_bits(), Ordering::Relaxed);
            }
            laps.lap(2);
            ready[1][side].set(i + 1);
            if !ready[1][1 - side].wait_past(i) {
                return laps.seconds;
            }
            laps.lap(3);
            let scale = self.clip_scale(n);
            {
                let g = self.summed[side].read().unwrap_or_else(|e| e.into_inner());
                Ppo::adam_on(l, mine.clone(), &g, scale, self.lr, self.held);
                let mut out = self.mailbox[side]
                    .write()
                    .unwrap_or_else(|e| e.into_inner());
                out.clear();
                out.extend_from_slice(&l.params[mine.clone()]);
            }
            laps.lap(4);
            ready[2][side].set(i + 1);
            if !ready[2][1 - side].wait_past(i) {
                return laps.seconds;
            }
            laps.lap(5);
            let other = self.mailbox[1 - side]
                .read()
                .unwrap_or_else(|e| e.into_inner());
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
    }

    /// The global-norm clip's factor of the summed gradient of `n` parameters, from both
    /// halves' estimates (both sides add them in the same order: the same factor), or from
    /// the exact chain over both halves when the estimate does not certify it.
    fn clip_scale(&self, n: usize) -> Option<f32> {
        let estimate = f64::from_bits(self.estimates[0].load(Ordering::Relaxed))
            + f64::from_bits(self.estimates[1].load(Ordering::Relaxed));
        let max = self.config.max_grad_norm;
        simd::certified_clip_factor(estimate, n, max).unwrap_or_else(|| {
            let (a, b) = (self.summed[0].read(), self.summed[1].read());
            let (a, b) = (
                a.unwrap_or_else(|e| e.into_inner()),
                b.unwrap_or_else(|e| e.into_inner()),
            );
            simd::exact_clip_factor(a.iter().chain(b.iter()), max)
        })
    }

    /// Everything back into the scratch for the next iteration.
    fn into_scratch(self, mut pools: [BufferPool<f32>; 2], mirror: Learner) -> UpdateScratch {
        for (side, pool) in pools.iter_mut().enumerate() {
            for slot in &self.slots[side] {
                if let Some((v, _)) = slot.write().unwrap_or_else(|e| e.into_inner()).take() {
                    pool.give(v);
                }
            }
        }
        let unlock = |h: Half| h.into_inner().unwrap_or_else(|e| e.into_inner());
        let [s0, s1] = self.summed;
        let [m0, m1] = self.mailbox;
        UpdateScratch {
            pools,
            summed: [unlock(s0), unlock(s1)],
            mailbox: [unlock(m0), unlock(m1)],
            mirror: Some(mirror),
        }
    }
}
