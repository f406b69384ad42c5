//! PPO's loss on one chunk of a minibatch — clipped surrogate, (clipped) value loss, entropy
//! bonus — and its gradient with respect to every parameter.

use crate::model::{BufferPool, Model};
use crate::nn::{self, Real};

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
    /// The teachers' actions `[n × joints]` (empty: no distillation term).
    pub teacher: Vec<R>,
    /// Each sample's distillation weight (with `teacher`; [`super::teacher`]).
    pub teacher_weight: Vec<R>,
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
    /// Whether the clipped surrogate is part of the loss (off: its statistics are still
    /// reported, its gradient is not applied).
    pub surrogate: bool,
    /// Minibatch size (the means divide by it, whatever the chunk).
    pub n: usize,
}

/// PPO's loss on `s` and its gradient with respect to every parameter:
/// `L = mean(max(−A·r, −A·clip(r, 1±ε))) + c_v · ½·mean(max((v − R)², (v_clip − R)²)) − c_e · H
/// + ½·mean c_d ‖μ − a_teacher‖²`, `r = exp(log π − log π_old)` (the last term only with
/// teachers, `c_d` each sample's weight); the distillation loss reported is unweighted. Returns (L, [policy loss, value loss, distillation loss, approx KL, clip
/// fraction], ∇L). `ent_coef` weighs the entropy of the state-independent Gaussian.
#[cfg(test)]
pub fn ppo_loss<R: Real>(
    model: &Model,
    p: &[R],
    s: &Samples<R>,
    k: &LossConsts,
    ent_coef: f64,
) -> (f64, [f64; 5], Vec<R>) {
    ppo_loss_in(model, p, s, k, ent_coef, &mut BufferPool::default())
}

/// `ppo_loss` with the passes' buffers (and the returned gradient) from `pool`.
pub fn ppo_loss_in<R: Real>(
    model: &Model,
    p: &[R],
    s: &Samples<R>,
    k: &LossConsts,
    ent_coef: f64,
    pool: &mut BufferPool<R>,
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
        w[i] = if u1 >= u2 && k.surrogate {
            -av * ratio / n
        } else {
            R::ZERO
        };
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
    let mut distill = 0.0f64;
    if !s.teacher.is_empty() {
        let rows = dmean
            .chunks_mut(a_dim)
            .zip(c.mean.chunks(a_dim))
            .zip(s.teacher.chunks(a_dim));
        for (((d, mean), teacher), &cd) in rows.zip(&s.teacher_weight) {
            for ((d, &mu), &t) in d.iter_mut().zip(mean).zip(teacher) {
                let sq = (half * (mu - t) * (mu - t)).f64() / k.n as f64;
                st[2] += sq;
                distill += cd.f64() * sq;
                *d += cd * (mu - t) / n;
            }
        }
    }
    model.backward_in(p, &c, &dmean, &dv, &mut grad, pool);
    c.recycle(pool);
    let ls = model.layout_log_std();
    for (gi, d) in grad[ls..ls + a_dim].iter_mut().zip(&dls) {
        *gi += *d - R::of(ent_coef);
    }
    let entropy = nn::gaussian_entropy(&log_std).f64();
    let surrogate = if k.surrogate { st[0] } else { 0.0 };
    let loss = surrogate + k.vf_coef * st[1] - ent_coef * entropy + distill;
    (loss, st, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use strider_runtime::blob::ModelKind;

    /// The whole PPO loss of GNN-embedding (clipped surrogate, clipped value loss, entropy,
    /// distillation)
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
            teacher: (0..b * joints)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            // Different weights per sample, one of them off.
            teacher_weight: (0..b).map(|i| 0.7 * (i % 3) as f64).collect(),
        };
        let k = LossConsts {
            clip: 0.2,
            vf_coef: 0.5,
            clip_vloss: true,
            surrogate: true,
            n: b,
        };
        let (_, _, g) = ppo_loss(&m, &p, &s, &k, 0.01);
        let worst = crate::nn::worst_fd_error(&p, &g, 1e-4, &|q| ppo_loss(&m, q, &s, &k, 0.01).0);
        assert!(worst < 1e-5, "worst relative gradient error {worst}");
    }
}
