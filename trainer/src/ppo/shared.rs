//! PPO over tasks of several skeletons with one set of weights: one [`Ppo`] per skeleton
//! (its worlds, its graph's [`Model`](crate::model::Model), its observation normaliser and
//! reward scale), all sharing one parameter vector and one Adam state.
//!
//! A GNN's weights do not depend on the graph (each round reads `[h ; mean h_N]`, the head
//! reads one joint node), so the same vector drives a 3-joint Hopper and a 6-joint
//! HalfCheetah. What the skeletons would otherwise fight over stays each one's own: the
//! observation normaliser (the layouts differ), the reward scale and the action noise
//! `log σ` (its own block of the vector). How the vector learns is
//! [`SkeletonUpdate`]'s: *joint* — every skeleton's rollout with the
//! same weights, then Adam steps that each follow one minibatch of every skeleton
//! (`update::joint_minibatches`) — or *sequential* — each skeleton's rollout and
//! `update_epochs` epochs of its own minibatches in turn, the weights and Adam state handed
//! on, each skeleton with its own KL-adaptive rate (a 6-joint policy's KL is not a 3-joint
//! one's).

use super::{Learner, Metrics, Ppo, SkeletonUpdate};

/// One learner per skeleton over one shared parameter vector (see the module).
pub struct SharedPpo {
    /// Per skeleton, in the order of the run's tasks.
    pub parts: Vec<Ppo>,
    /// The part whose learner holds the freshest shared state.
    fresh: usize,
}

impl SharedPpo {
    /// The parts' learners become one: every part starts from the first part's parameters
    /// and Adam state. Fails if the parts' parameter layouts differ.
    pub fn new(mut parts: Vec<Ppo>) -> anyhow::Result<SharedPpo> {
        let Some(first) = parts.first() else {
            anyhow::bail!("no skeleton to train");
        };
        let len = first.model.layout.len;
        anyhow::ensure!(
            parts.iter().all(|p| p.model.layout.len == len),
            "the skeletons' models are not laid out alike"
        );
        let total = first.total_iterations();
        anyhow::ensure!(
            parts.iter().all(|p| p.total_iterations() == total),
            "the skeletons' budgets give different iteration counts"
        );
        let shared = first.learner.clone();
        for p in &mut parts[1..] {
            take_shared(&mut p.learner, &shared);
        }
        Ok(SharedPpo { parts, fresh: 0 })
    }

    /// The learner holding the shared parameters, Adam state, iteration and seed (its
    /// `env_steps` and normalisers are its own skeleton's).
    pub fn learner(&self) -> &Learner {
        &self.parts[self.fresh].learner
    }

    /// Iterations done (the same for every part).
    pub fn iteration(&self) -> u64 {
        self.learner().iteration
    }

    /// Env steps done over all skeletons.
    pub fn env_steps(&self) -> u64 {
        self.parts.iter().map(|p| p.learner.env_steps).sum()
    }

    /// The env steps of all the iterations the budget allows: the budget rounded up to
    /// whole iterations.
    pub fn budget_env_steps(&self) -> u64 {
        let per_iteration: usize = self
            .parts
            .iter()
            .map(|p| p.config.num_envs * p.config.num_steps)
            .sum();
        self.total_iterations() * per_iteration as u64
    }

    /// Iterations the budget allows (the same for every part).
    pub fn total_iterations(&self) -> u64 {
        self.parts[0].total_iterations()
    }

    /// Task names, each part's in turn (the metrics' columns).
    pub fn task_names(&self) -> Vec<String> {
        self.parts
            .iter()
            .flat_map(|p| p.task_names.iter().cloned())
            .collect()
    }

    /// Restores the shared state into every part (after a checkpoint loaded each part's
    /// learner, the shared one into the first).
    pub fn share_from_first(&mut self) {
        let shared = self.parts[0].learner.clone();
        for p in &mut self.parts[1..] {
            take_shared(&mut p.learner, &shared);
        }
        self.fresh = 0;
    }

    /// One iteration of every part in turn; the metrics merged (losses weighted by each
    /// part's samples, episodes in [`SharedPpo::task_names`]' order).
    pub fn iterate(&mut self) -> Metrics {
        if let [one] = &mut self.parts[..] {
            return one.iterate();
        }
        if self.parts[0].config.skeleton_update == SkeletonUpdate::Joint {
            return self.iterate_joint();
        }
        let mut parts = Vec::with_capacity(self.parts.len());
        for k in 0..self.parts.len() {
            if k != self.fresh {
                let shared = self.parts[self.fresh].learner.clone();
                take_shared(&mut self.parts[k].learner, &shared);
            }
            parts.push(self.parts[k].iterate());
            self.fresh = k;
        }
        self.merge(parts)
    }

    /// [`SkeletonUpdate::Joint`]'s iteration: every part's rollout with the same weights,
    /// then one minibatch loop whose steps each follow all parts' samples
    /// ([`super::update::joint_minibatches`]); the learning rate adapts to the largest of
    /// the parts' mean KLs, so that no skeleton's policy moves faster than the target.
    fn iterate_joint(&mut self) -> Metrics {
        let shared = self.parts[self.fresh].learner.clone();
        for p in &mut self.parts {
            take_shared(&mut p.learner, &shared);
        }
        let prepared: Vec<_> = self.parts.iter_mut().map(|p| p.prepare()).collect();
        let lr = prepared[0].lr;
        let minibatches: Vec<Vec<&[usize]>> = prepared
            .iter()
            .zip(&self.parts)
            .map(|(pr, p)| pr.even_minibatches(&p.config))
            .collect();
        let samples: Vec<_> = prepared
            .iter()
            .zip(&self.parts)
            .map(|(pr, p)| p.samples(pr))
            .collect();
        let (stats, epochs) = self.joint_epochs(&minibatches, &samples, lr);
        drop((minibatches, samples));
        self.parts[0].floor_log_std();
        let shared = self.parts[0].learner.clone();
        for p in &mut self.parts[1..] {
            take_shared(&mut p.learner, &shared);
        }
        self.fresh = 0;
        let metrics: Vec<Metrics> = self
            .parts
            .iter_mut()
            .zip(prepared)
            .zip(&stats)
            .map(|((p, pr), st)| p.finish(pr, st))
            .collect();
        let kl = metrics.iter().map(|m| m.approx_kl).fold(0.0, f64::max);
        for p in &mut self.parts {
            p.adapt_learning_rate(lr, kl);
        }
        let mut merged = self.merge(metrics);
        merged.epochs = epochs;
        merged
    }

    /// The joint update's epochs (each epoch's minibatches of every part, `num_minibatches`
    /// per epoch), stopped after an epoch in which the largest of the parts' last-minibatch
    /// KLs exceeds `target_kl` ([`super::PpoConfig::target_kl`]); returns each part's
    /// statistics and the epochs run.
    fn joint_epochs(
        &mut self,
        minibatches: &[Vec<&[usize]>],
        samples: &[super::update::Flat<'_>],
        lr: f64,
    ) -> (Vec<Vec<[f64; 5]>>, usize) {
        let cfg = &self.parts[0].config;
        let (target, per_epoch) = (cfg.target_kl, cfg.num_minibatches.max(1));
        let epochs = minibatches.first().map_or(0, Vec::len).div_ceil(per_epoch);
        if target <= 0.0 || self.parts[0].pretraining() {
            let stats = super::update::joint_minibatches(&mut self.parts, minibatches, samples, lr);
            return (stats, epochs);
        }
        let mut stats = vec![Vec::new(); self.parts.len()];
        for e in 0..epochs {
            let window = e * per_epoch..(e + 1) * per_epoch;
            let epoch: Vec<Vec<&[usize]>> = minibatches
                .iter()
                .map(|m| m[window.clone()].to_vec())
                .collect();
            let part_stats = super::update::joint_minibatches(&mut self.parts, &epoch, samples, lr);
            let kl = part_stats
                .iter()
                .filter_map(|st| st.last().map(|v| v[3]))
                .fold(0.0, f64::max);
            for (all, part) in stats.iter_mut().zip(part_stats) {
                all.extend(part);
            }
            if kl > target {
                return (stats, e + 1);
            }
        }
        (stats, epochs)
    }

    /// The parts' metrics as one: losses weighted by each part's samples, episodes in
    /// [`SharedPpo::task_names`]' order, the first part's learning rate.
    fn merge(&self, parts: Vec<Metrics>) -> Metrics {
        let mut merged = Metrics::default();
        let mut weight_sum = 0.0;
        for (k, (m, part)) in parts.into_iter().zip(&self.parts).enumerate() {
            let w = (part.tasks.len() * part.config.num_steps) as f64;
            weight_sum += w;
            merged.policy_loss += w * m.policy_loss;
            merged.value_loss += w * m.value_loss;
            merged.distill_loss += w * m.distill_loss;
            merged.entropy += w * m.entropy;
            merged.approx_kl += w * m.approx_kl;
            merged.clipfrac += w * m.clipfrac;
            merged.explained_variance += w * m.explained_variance;
            if k == 0 {
                merged.learning_rate = m.learning_rate;
            }
            merged.epochs = merged.epochs.max(m.epochs);
            merged.episodes.extend(m.episodes);
            merged.rollout_s += m.rollout_s;
            merged.update_s += m.update_s;
            merged.iteration = m.iteration;
        }
        let w = weight_sum.max(1.0);
        for v in [
            &mut merged.policy_loss,
            &mut merged.value_loss,
            &mut merged.distill_loss,
            &mut merged.entropy,
            &mut merged.approx_kl,
            &mut merged.clipfrac,
            &mut merged.explained_variance,
        ] {
            *v /= w;
        }
        merged.env_steps = self.env_steps();
        merged
    }
}

/// `to` takes the shared state of `from`: parameters, Adam moments and step.
fn take_shared(to: &mut Learner, from: &Learner) {
    to.params.clone_from(&from.params);
    to.m.clone_from(&from.m);
    to.v.clone_from(&from.v);
    to.t = from.t;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{PpoConfig, WorldTask};
    use strider_sim::batch::Batch;

    /// A Hopper part and a HalfCheetah part of one compact GNN, two worlds each.
    fn parts(seed: u64) -> Vec<Ppo> {
        let config = PpoConfig {
            num_envs: 2,
            num_steps: 16,
            num_minibatches: 2,
            update_epochs: 2,
            ..PpoConfig::cleanrl()
        };
        parts_of(seed, [2, 2], &config)
    }

    /// [`parts`] with `worlds` worlds per part and `config`, four iterations' budget.
    fn parts_of(seed: u64, worlds: [usize; 2], config: &PpoConfig) -> Vec<Ppo> {
        let pool = strider_sim::family::Pool::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../sim/data/mixed-pool.toml"
        )))
        .expect("mixed pool");
        let tasks = ["hopper-00:ice", "half-cheetah-00:grass"].map(|n| pool.task(n).expect("task"));
        let widest = &tasks[1].robot;
        let g = widest.graph();
        let spec = crate::model::Spec {
            kind: strider_runtime::blob::ModelKind::GnnEmbedding,
            joints: tasks.iter().map(|t| t.robot.num_joints()).sum(),
            hidden: 8,
            rounds: 2,
            layers: vec![8],
            robot_embed: 4,
            env_embed: 4,
            update_layers: 1,
            node_embed: 0,
            node_rows: 0,
            critic: Vec::new(),
            robots: pool.robot_names().len(),
            grounds: pool.ground_names().len(),
            edges: g.edges.clone(),
            slots: g.slots.clone(),
        };
        let base = crate::model::Model::new(spec);
        let mut at = 0;
        tasks
            .iter()
            .zip(worlds)
            .map(|(t, n)| {
                let g = t.robot.graph();
                let model = base
                    .with_graph(t.robot.num_joints(), &g.edges, &g.slots, (at, 0))
                    .expect("graph");
                at += t.robot.num_joints();
                let worlds = vec![WorldTask::of(t); n];
                let descs = vec![(t.robot.clone(), t.ground.clone()); n];
                let budget = (4 * n * config.num_steps) as u64;
                let config = PpoConfig {
                    num_envs: n,
                    ..config.clone()
                };
                Ppo::new(
                    model,
                    config,
                    Batch::new(&descs, seed),
                    worlds,
                    seed,
                    budget,
                )
            })
            .collect()
    }

    #[test]
    fn a_sequential_update_trains_every_part_in_turn() {
        let mut p = parts(3);
        for part in &mut p {
            part.config.skeleton_update = SkeletonUpdate::Sequential;
        }
        let mut shared = SharedPpo::new(p).expect("shared");
        let start = shared.learner().params.clone();
        let m = shared.iterate();
        assert_eq!(m.episodes.len(), 2);
        assert_eq!(shared.env_steps(), 64);
        let after = shared.learner().params.clone();
        assert_ne!(start, after, "an iteration moves the weights");
        // The Adam step counts both parts' minibatches: 2 epochs × 2 minibatches each.
        assert_eq!(shared.learner().t, 8);
        // The next iteration's first part starts from the last part's weights.
        shared.iterate();
        assert_eq!(shared.iteration(), 2);
        assert_eq!(shared.parts[0].learner.t, 12);
        // Each skeleton's action noise is its own block of the one vector.
        let (hopper, cheetah) = (&shared.parts[0].model, &shared.parts[1].model);
        assert_eq!(hopper.layout_log_std() + 3, cheetah.layout_log_std());
        assert_eq!(cheetah.log_std(&shared.learner().params).len(), 6);
    }

    #[test]
    fn a_joint_update_takes_one_step_per_minibatch_of_all_parts() {
        let with = |seed, update| {
            let mut p = parts(seed);
            for part in &mut p {
                part.config.skeleton_update = update;
                part.config.kl_target = 0.01;
            }
            SharedPpo::new(p).expect("shared")
        };
        let joint = |seed| with(seed, SkeletonUpdate::Joint);
        let mut shared = joint(3);
        let start = shared.learner().params.clone();
        let m = shared.iterate();
        assert_eq!(m.episodes.len(), 2);
        assert_eq!(shared.env_steps(), 64);
        // 2 epochs × 2 minibatches, each step over both skeletons' samples.
        assert_eq!(shared.learner().t, 4);
        let after = shared.learner().params.clone();
        assert_ne!(start, after, "an iteration moves the weights");
        for p in &shared.parts {
            assert_eq!(
                p.learner.params, after,
                "every part holds the shared weights"
            );
            assert_eq!(p.learner.adaptive_lr, shared.parts[0].learner.adaptive_lr);
        }
        assert!(shared.parts[0].learner.adaptive_lr.is_some());
        // The same seed gives the same bits on one thread and on two (the parts' gradients
        // side by side); the sequential update other ones.
        let on = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool");
            pool.install(|| {
                let mut again = joint(3);
                again.iterate();
                again.learner().params.clone()
            })
        };
        assert_eq!(on(1), after);
        assert_eq!(on(2), after);
        let mut sequential = with(3, SkeletonUpdate::Sequential);
        sequential.iterate();
        assert_ne!(sequential.learner().params, after);
    }

    /// One joint iteration of a two-world and a one-world part of `num_steps` steps each.
    fn unequal_iteration(
        num_steps: usize,
        num_minibatches: usize,
        epochs: usize,
    ) -> (SharedPpo, Metrics) {
        let config = PpoConfig {
            num_steps,
            num_minibatches,
            update_epochs: epochs,
            ..PpoConfig::cleanrl()
        };
        let mut shared = SharedPpo::new(parts_of(5, [2, 1], &config)).expect("shared");
        let m = shared.iterate();
        (shared, m)
    }

    #[test]
    fn a_joint_update_pairs_minibatches_of_unequal_parts() {
        // 2 × 15 and 1 × 15 samples in 4 minibatches: 8,8,7,7 and 4,4,4,3 — one Adam step
        // per pair, however the samples divide.
        let (shared, m) = unequal_iteration(15, 4, 2);
        assert_eq!(shared.learner().t, 8);
        assert_eq!(shared.env_steps(), 45);
        assert!(m.policy_loss.is_finite() && m.approx_kl.is_finite());
        // More minibatches than one part has samples: its empty ones are skipped.
        let (shared, m) = unequal_iteration(3, 5, 1);
        assert_eq!(shared.learner().t, 5);
        assert!(m.policy_loss.is_finite());
    }

    #[test]
    fn parts_of_different_layouts_are_refused() {
        let mut p = parts(1);
        let other = crate::model::Model::new(crate::model::tests::spec(
            strider_runtime::blob::ModelKind::GnnEmbedding,
        ));
        p[1].model = other;
        assert!(SharedPpo::new(p).is_err());
    }
}
