//! Step 1 of an iteration, the rollout: every world runs `num_steps` steps with the current
//! policy, its own seeded noise, in parallel over chunks of worlds.

use super::link::LinkSim;
use super::Ppo;
use crate::model::{BufferPool, Cache, ObsNorm};
use crate::nn;
use rand::{Rng, SeedableRng};
use strider_sim::batch::{env_seed, Slot};

/// The rollout buffer of one world.
#[derive(Clone, Debug, Default)]
pub(super) struct Trajectory {
    pub(super) obs: Vec<f32>,
    /// The robot row every sample read (the task's, or the `any` row under embedding
    /// dropout).
    pub(super) robot: usize,
    /// The ground row of each sample (its stretch's on a course).
    pub(super) ground: Vec<usize>,
    pub(super) raw_obs: Vec<Vec<f64>>,
    pub(super) actions: Vec<f32>,
    pub(super) logp: Vec<f32>,
    pub(super) values: Vec<f32>,
    pub(super) rewards: Vec<f64>,
    pub(super) terminal: Vec<bool>,
    /// Bootstrap value added at truncations (already discounted by γ).
    pub(super) bootstrap: Vec<f64>,
    pub(super) last_value: f32,
    /// The teacher's action on each observation seen (empty without teachers).
    pub(super) teacher: Vec<f32>,
    pub(super) finished: Vec<(f64, usize)>,
}

/// The robot row a world reads for one rollout, and the ground row it reads throughout
/// it if dropped: with probability `p` each, the `any` rows (`any_rows`) instead of the
/// task's. The draws have their own generator, so the policy's noise is the same with
/// dropout on or off.
fn dropped_rows(
    p: f64,
    any_rows: (usize, usize),
    task: &super::WorldTask,
    world_seed: u64,
) -> (usize, Option<usize>) {
    if p <= 0.0 {
        return (task.robot, None);
    }
    let mut rng = rand::rngs::SmallRng::seed_from_u64(world_seed ^ 0x414E_5952_4F57);
    let robot = if rng.random_bool(p) {
        any_rows.0
    } else {
        task.robot
    };
    (robot, rng.random_bool(p).then_some(any_rows.1))
}

/// `raw` (f64, from the simulator) normalised into `out`.
fn apply_norm(norm: &ObsNorm, raw: &[f64], out: &mut [f32]) {
    let r: Vec<f32> = raw.iter().map(|&v| v as f32).collect();
    norm.apply(&r, out);
}

/// A standard normal draw (Box–Muller), deterministic per RNG.
pub(crate) fn standard_normal(rng: &mut rand::rngs::SmallRng) -> f32 {
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

impl Ppo {
    /// Step 1, the rollout: every world runs `num_steps` steps with the current policy, in
    /// parallel, each thread over its own chunk of worlds (no per-step synchronisation).
    pub(super) fn rollout(&mut self) -> Vec<Trajectory> {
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
        // Under embedding dropout each table's last row is its `any` row.
        let any_rows = (
            model.spec.robots.saturating_sub(1),
            model.spec.grounds.saturating_sub(1),
        );
        // The parameters are fixed for the whole rollout: transpose the weights once, not
        // on every forward pass (the same numbers), and build the normaliser once.
        let wt = model.transposed(params);
        let obs_norm = stat.normaliser(cfg.obs_clip);
        let teachers = self.teachers.as_ref();
        let drive = teachers.map_or(0.0, |t| t.drive_probability(self.learner.env_steps));
        let chunks = self.batch.par_chunks(|chunk: &mut [Slot]| {
            let mut pool = BufferPool::default();
            let policies = teachers.map(|t| t.policies());
            let mut ws = Box::new(strider_runtime::model::Workspace::new());
            let mut label = vec![0.0f32; a_dim];
            let mut out = Vec::with_capacity(chunk.len());
            for slot in chunk.iter_mut() {
                let task = &tasks[slot.index];
                let world_seed = env_seed(
                    seed ^ iteration.wrapping_mul(0xA24B_AED4_963E_E407),
                    slot.index,
                );
                let mut rng = rand::rngs::SmallRng::seed_from_u64(world_seed);
                // The link's draws have their own generator: the policy's noise is the same
                // with the augmentation on or off.
                let mut link = (cfg.link_drop_pct > 0.0).then(|| {
                    LinkSim::new(
                        cfg.link_drop_pct,
                        cfg.link_hold_periods,
                        cfg.link_command_repeat,
                        a_dim,
                        world_seed ^ 0x6C69_6E6B,
                    )
                });
                // Whether the teacher drives a step has its own generator too.
                let mut coin = rand::rngs::SmallRng::seed_from_u64(world_seed ^ 0x7EAC_4E55);
                let (robot, any_ground) =
                    dropped_rows(cfg.embed_dropout, any_rows, task, world_seed);
                let mut tr = Trajectory {
                    robot,
                    ..Trajectory::default()
                };
                let mut norm = vec![0.0f32; od];
                // The policy and value of a raw observation (normalised into `norm`).
                let evaluate = |raw: &[f64],
                                ground: usize,
                                norm: &mut [f32],
                                pool: &mut BufferPool<f32>|
                 -> Cache<f32> {
                    apply_norm(&obs_norm, raw, norm);
                    model.forward_with(params, Some(&wt), norm, &[robot], &[ground], pool)
                };
                for _ in 0..cfg.num_steps {
                    let seen = match link.as_mut() {
                        Some(l) => l.observe(&slot.obs).to_vec(),
                        None => slot.obs.clone(),
                    };
                    let ground =
                        any_ground.unwrap_or_else(|| task.ground_at(slot.env.state().qpos[0]));
                    let c = evaluate(&seen, ground, &mut norm, &mut pool);
                    if let (Some(t), Some(p)) = (teachers, policies.as_deref()) {
                        t.label(p, &mut ws, slot.index, &seen, &mut label);
                        tr.teacher.extend_from_slice(&label);
                    }
                    let mut action: Vec<f32> = (0..a_dim)
                        .map(|k| {
                            let eps: f32 = standard_normal(&mut rng);
                            c.mean[k] + log_std[k].exp() * eps
                        })
                        .collect();
                    if drive > 0.0 && coin.random_bool(drive) {
                        action.copy_from_slice(&label);
                    }
                    let mut lp = [0.0f32];
                    nn::gaussian_log_prob(&c.mean, &log_std, &action, a_dim, &mut lp);
                    tr.ground.push(ground);
                    tr.raw_obs.push(seen);
                    tr.obs.extend_from_slice(&norm);
                    tr.actions.extend_from_slice(&action);
                    tr.logp.push(lp[0]);
                    tr.values.push(c.value[0]);
                    c.recycle(&mut pool);
                    let a64: Vec<f64> = match link.as_mut() {
                        Some(l) => l.apply(&action),
                        None => action.iter().map(|&a| a as f64).collect(),
                    };
                    let step = match slot.step(&a64) {
                        Ok(s) => s,
                        Err(_) => break,
                    };
                    if step.info.terminated || step.info.truncated {
                        if let Some(l) = link.as_mut() {
                            l.reset();
                        }
                    }
                    tr.rewards.push(step.info.reward);
                    tr.terminal.push(step.info.terminated);
                    let mut boot = 0.0;
                    if step.info.truncated {
                        // The world has been reset: the last sample's ground stands for
                        // the truncated episode's.
                        let c = evaluate(&step.obs, ground, &mut norm, &mut pool);
                        boot = c.value[0] as f64;
                        c.recycle(&mut pool);
                    }
                    tr.bootstrap.push(boot);
                    if let Some((ret, len, _)) = step.finished {
                        tr.finished.push((ret, len));
                    }
                }
                let ground = any_ground.unwrap_or_else(|| task.ground_at(slot.env.state().qpos[0]));
                let c = evaluate(&slot.obs, ground, &mut norm, &mut pool);
                tr.last_value = c.value[0];
                c.recycle(&mut pool);
                out.push(tr);
            }
            out
        });
        chunks.into_iter().flatten().collect()
    }
}
