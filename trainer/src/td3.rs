//! Off-policy fine-tuning (TD3: twin critics, target-policy smoothing, delayed actor
//! updates; Fujimoto et al. 2018, with CleanRL's defaults) of a [`Ppo`]'s network on its
//! worlds. The actor is the network's policy mean — the very output a blob runs, clamped to
//! the blob's action limits — so what is learnt exports unchanged; the critics are two
//! MLPs on the normalised observation, the ground (one-hot) and the action. Unlike PPO,
//! every transition stays in a replay buffer and is reused by many updates: what few-shot
//! adaptation needs from a budget of 100k env steps.
//!
//! The [`Ppo`] only lends its state: the model and parameters (`learner.params`), the
//! frozen mask (what may learn), the fixed observation normaliser, the worlds and the
//! env-step count; its PPO machinery does not run.

use crate::kernels::simd;
use crate::model::{BufferPool, Cache, Model, ObsNorm};
use crate::nn::Dense;
use crate::ppo::rollout::standard_normal;
use crate::ppo::Ppo;
use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};

/// The action limits every exported blob carries ([`crate::blob_writer::ACTION_LIMIT`]):
/// the critic sees the action the runtime would send.
const LIMIT: f32 = crate::blob_writer::ACTION_LIMIT;

/// TD3's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Td3Config {
    /// Transitions per update.
    pub batch: usize,
    /// Discount.
    pub gamma: f64,
    /// Polyak rate of the target networks.
    pub tau: f32,
    /// σ of the smoothing noise on the target action.
    pub policy_noise: f32,
    /// The smoothing noise's clip.
    pub noise_clip: f32,
    /// σ of the exploration noise on the executed action.
    pub explore_std: f32,
    /// Critic updates per actor update.
    pub policy_delay: u64,
    /// Adam rate of the critics.
    pub critic_lr: f64,
    /// Adam rate of the actor.
    pub actor_lr: f64,
    /// Hidden widths of each critic.
    pub critic_widths: Vec<usize>,
    /// Transitions in the buffer before the critics first learn.
    pub learning_starts: usize,
    /// Env steps before the actor first learns (the critics learn from the held policy's
    /// data first).
    pub actor_starts: u64,
    /// TD3+BC's α (Fujimoto & Gu 2021) when positive: the actor's loss becomes
    /// `−α Q / mean|Q| + mean (π − π_start)²`, a pull toward the policy it started from.
    pub bc_alpha: f64,
}

impl Default for Td3Config {
    /// CleanRL's `td3_continuous_action.py` defaults, but for a shorter start: the buffer
    /// fills from a trained policy, not from random actions.
    fn default() -> Td3Config {
        Td3Config {
            batch: 256,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            explore_std: 0.1,
            policy_delay: 2,
            critic_lr: 3e-4,
            actor_lr: 3e-4,
            critic_widths: vec![256, 256],
            learning_starts: 2048,
            actor_starts: 0,
            bc_alpha: 0.0,
        }
    }
}

/// A critic's layout: ReLU MLP from `[obs ; ground one-hot ; action]` to one value.
struct Critic {
    layers: Vec<Dense>,
    len: usize,
}

impl Critic {
    fn new(inputs: usize, widths: &[usize]) -> Critic {
        let mut len = 0;
        let mut width = inputs;
        let mut layers = Vec::new();
        for &h in widths.iter().chain([&1]) {
            layers.push(Dense::alloc(width, h, &mut len));
            width = h;
        }
        Critic { layers, len }
    }

    /// PyTorch's default initialisation: weights and biases uniform in ±1/√fan-in.
    fn init(&self, rng: &mut rand::rngs::SmallRng) -> Vec<f32> {
        let mut p = vec![0.0f32; self.len];
        for l in &self.layers {
            let s = (1.0 / l.inputs as f32).sqrt();
            for w in &mut p[l.w..l.b + l.outputs] {
                *w = rng.random_range(-s..s);
            }
        }
        p
    }

    /// Every layer's output for `rows` inputs `x` (ReLU on all but the last, `[rows]`).
    fn forward(&self, p: &[f32], x: &[f32], rows: usize) -> Vec<Vec<f32>> {
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (k, l) in self.layers.iter().enumerate() {
            let input = if k == 0 { x } else { &acts[k - 1] };
            let mut y = vec![0.0f32; rows * l.outputs];
            l.forward_with(p, None, input, rows, &mut y);
            if k + 1 < self.layers.len() {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            acts.push(y);
        }
        acts
    }

    /// Back from `dq` (`[rows]`, the loss's gradient in each output) through the hidden
    /// layers: accumulates the parameters' gradient into `g` when given, and returns the
    /// gradient in the input columns `cols` when asked.
    fn backward(
        &self,
        p: &[f32],
        x: &[f32],
        acts: &[Vec<f32>],
        dq: &[f32],
        mut g: Option<&mut [f32]>,
        cols: Option<std::ops::Range<usize>>,
    ) -> Vec<f32> {
        let rows = dq.len();
        let mut dy = dq.to_vec();
        for k in (0..self.layers.len()).rev() {
            let l = &self.layers[k];
            let input = if k == 0 { x } else { &acts[k - 1] };
            if k == 0 {
                if let Some(g) = g.as_deref_mut() {
                    l.backward(p, input, &dy, rows, g, None);
                }
                return match cols {
                    Some(c) => {
                        let mut dx = vec![0.0f32; rows * c.len()];
                        l.input_gradient_cols(p, &dy, rows, c, &mut dx);
                        dx
                    }
                    None => Vec::new(),
                };
            }
            let mut dx = vec![0.0f32; rows * l.inputs];
            match g.as_deref_mut() {
                Some(g) => l.backward(p, input, &dy, rows, g, Some(&mut dx)),
                None => l.input_gradient_cols(p, &dy, rows, 0..l.inputs, &mut dx),
            }
            for (d, &a) in dx.iter_mut().zip(input) {
                if a <= 0.0 {
                    *d = 0.0;
                }
            }
            dy = dx;
        }
        Vec::new()
    }
}

/// Adam's state for one parameter vector (ε 1e-8, PyTorch's).
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    lr: f64,
}

impl Adam {
    fn new(len: usize, lr: f64) -> Adam {
        Adam {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
            lr,
        }
    }

    fn step(&mut self, p: &mut [f32], g: &[f32]) {
        self.t += 1;
        let (b1, b2) = (0.9f64, 0.999f64);
        let step = (self.lr * (1.0 - b2.powi(self.t)).sqrt() / (1.0 - b1.powi(self.t))) as f32;
        simd::adam(
            p,
            &mut self.m,
            &mut self.v,
            g,
            None,
            b1 as f32,
            b2 as f32,
            step,
            1e-8,
        );
    }
}

/// Transitions, flat: the buffer of every one seen, and each minibatch sampled from it.
#[derive(Default)]
struct Replay {
    obs: Vec<f32>,
    next: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    /// Terminated (no bootstrap); truncated episodes' last steps are not stored.
    terminal: Vec<bool>,
    ground: Vec<usize>,
    next_ground: Vec<usize>,
}

impl Replay {
    fn len(&self) -> usize {
        self.reward.len()
    }

    /// Appends `from`'s transition `i` (`od` observation and `a_dim` action values each).
    fn push_from(&mut self, from: &Replay, i: usize, od: usize, a_dim: usize) {
        self.obs.extend_from_slice(&from.obs[i * od..(i + 1) * od]);
        self.next
            .extend_from_slice(&from.next[i * od..(i + 1) * od]);
        self.action
            .extend_from_slice(&from.action[i * a_dim..(i + 1) * a_dim]);
        self.reward.push(from.reward[i]);
        self.terminal.push(from.terminal[i]);
        self.ground.push(from.ground[i]);
        self.next_ground.push(from.next_ground[i]);
    }
}

/// Policy means of `model` with parameters `p` for the normalised observations `obs`
/// (`[rows × obs]`) on grounds `ground`, all read as robot row `robot`, and the forward
/// pass's cache.
fn actor(
    model: &Model,
    robot: usize,
    pool: &mut BufferPool<f32>,
    p: &[f32],
    obs: &[f32],
    ground: &[usize],
) -> Cache<f32> {
    model.forward_with(p, None, obs, &vec![robot; ground.len()], ground, pool)
}

/// TD3's state beside the [`Ppo`] whose network it trains.
pub struct Td3 {
    cfg: Td3Config,
    critic: Critic,
    /// The two critics' parameters, their targets and optimisers.
    q: [Vec<f32>; 2],
    q_target: [Vec<f32>; 2],
    q_adam: [Adam; 2],
    actor_target: Vec<f32>,
    /// The parameters the actor started from (with `bc_alpha`).
    actor_start: Vec<f32>,
    actor_adam: Adam,
    replay: Replay,
    rng: rand::rngs::SmallRng,
    /// The robot row every world reads.
    robot: usize,
    norm: ObsNorm,
    updates: u64,
    pool: BufferPool<f32>,
}

impl Td3 {
    /// TD3 on `ppo`'s network and worlds, every world reading robot row `robot`.
    pub fn new(ppo: &Ppo, robot: usize, cfg: Td3Config, seed: u64) -> Result<Td3> {
        if cfg.batch == 0 || cfg.policy_delay == 0 || cfg.critic_widths.contains(&0) {
            bail!("td3: batch, policy delay and critic widths must be positive");
        }
        let s = &ppo.model.spec;
        let critic = Critic::new(s.obs_dim() + s.grounds + s.joints, &cfg.critic_widths);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed ^ 0x7D3_C817);
        let q = [critic.init(&mut rng), critic.init(&mut rng)];
        let len = critic.len;
        Ok(Td3 {
            q_target: q.clone(),
            q,
            q_adam: [Adam::new(len, cfg.critic_lr), Adam::new(len, cfg.critic_lr)],
            actor_target: ppo.learner.params.clone(),
            actor_start: ppo.learner.params.clone(),
            actor_adam: Adam::new(ppo.learner.params.len(), cfg.actor_lr),
            critic,
            replay: Replay::default(),
            rng,
            robot,
            norm: ppo.obs_norm(),
            updates: 0,
            pool: BufferPool::default(),
            cfg,
        })
    }

    /// One step of every world with the current policy plus exploration noise (the held
    /// policy, unless the actor has started), then the updates those env steps owe.
    pub fn step(&mut self, ppo: &mut Ppo) -> Result<()> {
        let od = ppo.model.spec.obs_dim();
        let a_dim = ppo.model.spec.joints;
        let worlds = ppo.batch.len();
        let mut obs = vec![0.0f32; worlds * od];
        let mut ground = Vec::with_capacity(worlds);
        for (k, slot) in ppo.batch.slots().iter().enumerate() {
            let raw: Vec<f32> = slot.obs.iter().map(|&v| v as f32).collect();
            self.norm.apply(&raw, &mut obs[k * od..(k + 1) * od]);
            ground.push(ppo.tasks[slot.index].ground_at(slot.env.state().qpos[0]));
        }
        let c = actor(
            &ppo.model,
            self.robot,
            &mut self.pool,
            &ppo.learner.params,
            &obs,
            &ground,
        );
        let mut actions = vec![0.0f32; worlds * a_dim];
        for (a, &m) in actions.iter_mut().zip(&c.mean) {
            *a = (m.clamp(-LIMIT, LIMIT) + self.cfg.explore_std * standard_normal(&mut self.rng))
                .clamp(-LIMIT, LIMIT);
        }
        c.recycle(&mut self.pool);
        let a64: Vec<Vec<f64>> = actions
            .chunks_exact(a_dim)
            .map(|a| a.iter().map(|&v| v as f64).collect())
            .collect();
        let steps = match ppo.batch.step(&a64) {
            Ok(s) => s,
            Err((k, e)) => bail!("td3: world {k} refused its action: {e}"),
        };
        for (k, st) in steps.iter().enumerate() {
            if st.info.truncated && !st.info.terminated {
                continue;
            }
            let raw: Vec<f32> = st.obs.iter().map(|&v| v as f32).collect();
            let mut next = vec![0.0f32; od];
            self.norm.apply(&raw, &mut next);
            let r = &mut self.replay;
            r.obs.extend_from_slice(&obs[k * od..(k + 1) * od]);
            r.next.extend_from_slice(&next);
            r.action
                .extend_from_slice(&actions[k * a_dim..(k + 1) * a_dim]);
            r.reward.push(st.info.reward as f32);
            r.terminal.push(st.info.terminated);
            r.ground.push(ground[k]);
            // The ground under the torso after the step: a stored step's world has not
            // been reset unless it terminated, and then nothing bootstraps from it.
            let slot = &ppo.batch.slots()[k];
            r.next_ground
                .push(ppo.tasks[slot.index].ground_at(slot.env.state().qpos[0]));
        }
        ppo.learner.env_steps += worlds as u64;
        if self.replay.len() >= self.cfg.learning_starts.max(self.cfg.batch) {
            // One update per env step, as CleanRL's.
            for _ in 0..worlds {
                self.update(ppo)?;
            }
        }
        Ok(())
    }

    /// A uniform minibatch from the buffer.
    fn sample(&mut self, od: usize, a_dim: usize) -> Replay {
        let mut mb = Replay::default();
        for _ in 0..self.cfg.batch {
            let i = self.rng.random_range(0..self.replay.len());
            mb.push_from(&self.replay, i, od, a_dim);
        }
        mb
    }

    /// The critics' input rows `[obs ; one-hot ground ; action]`.
    fn critic_input(obs: &[f32], ground: &[usize], action: &[f32], grounds: usize) -> Vec<f32> {
        let rows = ground.len();
        let od = obs.len() / rows;
        let a_dim = action.len() / rows;
        let mut x = Vec::with_capacity(rows * (od + grounds + a_dim));
        for k in 0..rows {
            x.extend_from_slice(&obs[k * od..(k + 1) * od]);
            x.extend((0..grounds).map(|g| if g == ground[k] { 1.0 } else { 0.0 }));
            x.extend_from_slice(&action[k * a_dim..(k + 1) * a_dim]);
        }
        x
    }

    /// One critic update, and every `policy_delay`-th one an actor update and the targets'
    /// Polyak step.
    fn update(&mut self, ppo: &mut Ppo) -> Result<()> {
        let s = ppo.model.spec.clone();
        let (od, a_dim) = (s.obs_dim(), s.joints);
        let mb = self.sample(od, a_dim);
        let n = self.cfg.batch;
        // The target: r + γ (1 − terminal) min_i Q_i'(s', clamp(π'(s') + clipped noise)).
        let c = actor(
            &ppo.model,
            self.robot,
            &mut self.pool,
            &self.actor_target,
            &mb.next,
            &mb.next_ground,
        );
        let mut next_action = c.mean.clone();
        c.recycle(&mut self.pool);
        let clip = self.cfg.noise_clip;
        for a in &mut next_action {
            let eps = (self.cfg.policy_noise * standard_normal(&mut self.rng)).clamp(-clip, clip);
            *a = (a.clamp(-LIMIT, LIMIT) + eps).clamp(-LIMIT, LIMIT);
        }
        let xn = Self::critic_input(&mb.next, &mb.next_ground, &next_action, s.grounds);
        let q1 = self.critic.forward(&self.q_target[0], &xn, n);
        let q2 = self.critic.forward(&self.q_target[1], &xn, n);
        let (q1, q2) = (&q1[q1.len() - 1], &q2[q2.len() - 1]);
        let gamma = self.cfg.gamma as f32;
        let y: Vec<f32> = (0..n)
            .map(|k| {
                let boot = if mb.terminal[k] {
                    0.0
                } else {
                    q1[k].min(q2[k])
                };
                mb.reward[k] + gamma * boot
            })
            .collect();
        // The critics: mean squared error to y.
        let x = Self::critic_input(&mb.obs, &mb.ground, &mb.action, s.grounds);
        for i in 0..2 {
            let acts = self.critic.forward(&self.q[i], &x, n);
            let q = &acts[acts.len() - 1];
            let dq: Vec<f32> = (0..n).map(|k| 2.0 * (q[k] - y[k]) / n as f32).collect();
            if dq.iter().any(|v| !v.is_finite()) {
                bail!("td3: non-finite critic loss after {} updates", self.updates);
            }
            let mut g = vec![0.0f32; self.critic.len];
            self.critic
                .backward(&self.q[i], &x, &acts, &dq, Some(&mut g), None);
            self.q_adam[i].step(&mut self.q[i], &g);
        }
        self.updates += 1;
        if !self.updates.is_multiple_of(self.cfg.policy_delay) {
            return Ok(());
        }
        if ppo.learner.env_steps >= self.cfg.actor_starts {
            self.actor_update(ppo, &mb)?;
        }
        let tau = self.cfg.tau;
        let polyak = |t: &mut [f32], p: &[f32]| {
            for (t, &p) in t.iter_mut().zip(p) {
                *t += tau * (p - *t);
            }
        };
        for i in 0..2 {
            polyak(&mut self.q_target[i], &self.q[i]);
        }
        polyak(&mut self.actor_target, &ppo.learner.params);
        Ok(())
    }

    /// The actor's step up Q₁'s gradient in the action at its own clamped mean: the
    /// gradient passes where the mean lies inside the limits or points back into them.
    fn actor_update(&mut self, ppo: &mut Ppo, mb: &Replay) -> Result<()> {
        let s = ppo.model.spec.clone();
        let (od, a_dim, n) = (s.obs_dim(), s.joints, self.cfg.batch);
        let params = &ppo.learner.params;
        let c = actor(
            &ppo.model,
            self.robot,
            &mut self.pool,
            params,
            &mb.obs,
            &mb.ground,
        );
        let action: Vec<f32> = c.mean.iter().map(|m| m.clamp(-LIMIT, LIMIT)).collect();
        let x = Self::critic_input(&mb.obs, &mb.ground, &action, s.grounds);
        let acts = self.critic.forward(&self.q[0], &x, n);
        let dq = vec![1.0 / n as f32; n];
        let at = od + s.grounds;
        let dq_da = self
            .critic
            .backward(&self.q[0], &x, &acts, &dq, None, Some(at..at + a_dim));
        // The loss is −mean Q (times λ with TD3+BC): its gradient in the mean is −λ dQ/da.
        let (lambda, start) = if self.cfg.bc_alpha > 0.0 {
            let q = &acts[acts.len() - 1];
            let scale = q.iter().map(|v| v.abs() as f64).sum::<f64>() / n as f64;
            let cs = actor(
                &ppo.model,
                self.robot,
                &mut self.pool,
                &self.actor_start,
                &mb.obs,
                &mb.ground,
            );
            let m = cs.mean.clone();
            cs.recycle(&mut self.pool);
            ((self.cfg.bc_alpha / scale.max(1e-6)) as f32, Some(m))
        } else {
            (1.0, None)
        };
        let dmean: Vec<f32> = c
            .mean
            .iter()
            .zip(&dq_da)
            .enumerate()
            .map(|(k, (&m, &d))| {
                let bc = start
                    .as_ref()
                    .map_or(0.0, |s| 2.0 * (m - s[k]) / (n * a_dim) as f32);
                let d = lambda * d - bc;
                let outward = (m > LIMIT && d > 0.0) || (m < -LIMIT && d < 0.0);
                if outward {
                    0.0
                } else {
                    -d
                }
            })
            .collect();
        let mut g = vec![0.0f32; params.len()];
        let dvalue = vec![0.0f32; n];
        ppo.model
            .backward_in(params, &c, &dmean, &dvalue, &mut g, &mut self.pool);
        c.recycle(&mut self.pool);
        if let Some(frozen) = &ppo.frozen {
            for (g, &f) in g.iter_mut().zip(frozen) {
                if f {
                    *g = 0.0;
                }
            }
        }
        if g.iter().any(|v| !v.is_finite()) {
            bail!(
                "td3: non-finite actor gradient after {} updates",
                self.updates
            );
        }
        self.actor_adam.step(&mut ppo.learner.params, &g);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The critic's backward pass is the derivative of its forward pass, in the
    /// parameters and in the action columns (finite differences, f32 with a wide step).
    #[test]
    fn the_critic_gradient_is_its_outputs() {
        let critic = Critic::new(5, &[7, 6]);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let p = critic.init(&mut rng);
        let rows = 4;
        let x: Vec<f32> = (0..rows * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
        let dq: Vec<f32> = (0..rows).map(|_| rng.random_range(-1.0..1.0)).collect();
        let f = |p: &[f32], x: &[f32]| -> f64 {
            let acts = critic.forward(p, x, rows);
            acts[acts.len() - 1]
                .iter()
                .zip(&dq)
                .map(|(&q, &d)| (q * d) as f64)
                .sum()
        };
        let acts = critic.forward(&p, &x, rows);
        let mut g = vec![0.0f32; critic.len];
        let dx = critic.backward(&p, &x, &acts, &dq, Some(&mut g), Some(3..5));
        let h = 1e-2f32;
        for i in (0..critic.len).step_by(5) {
            let (mut hi, mut lo) = (p.clone(), p.clone());
            hi[i] += h;
            lo[i] -= h;
            let fd = (f(&hi, &x) - f(&lo, &x)) / (2.0 * h as f64);
            assert!(
                (fd - g[i] as f64).abs() < 2e-2,
                "param {i}: {fd} vs {}",
                g[i]
            );
        }
        for r in 0..rows {
            for (j, col) in (3..5).enumerate() {
                let (mut hi, mut lo) = (x.clone(), x.clone());
                hi[r * 5 + col] += h;
                lo[r * 5 + col] -= h;
                let fd = (f(&p, &hi) - f(&p, &lo)) / (2.0 * h as f64);
                let got = dx[r * 2 + j] as f64;
                assert!((fd - got).abs() < 2e-2, "input {r},{col}: {fd} vs {got}");
            }
        }
    }

    /// Without the parameters' gradient the input gradient is the same.
    #[test]
    fn the_input_gradient_does_not_need_the_parameters_gradient() {
        let critic = Critic::new(4, &[8]);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let p = critic.init(&mut rng);
        let x: Vec<f32> = (0..12).map(|_| rng.random_range(-1.0..1.0)).collect();
        let acts = critic.forward(&p, &x, 3);
        let dq = [0.5f32, -1.0, 2.0];
        let mut g = vec![0.0f32; critic.len];
        let with = critic.backward(&p, &x, &acts, &dq, Some(&mut g), Some(2..4));
        let without = critic.backward(&p, &x, &acts, &dq, None, Some(2..4));
        assert_eq!(with, without);
    }
}
