//! Fitting a ground estimator to a frozen policy (`strider estimator`): labelled rollouts of
//! the policy in the simulator, then a small MLP trained by cross-entropy to name the ground
//! under the robot from the runtime's window of recent steps
//! ([`strider_runtime::estimator::GroundWindow`], whose input vectors are the training
//! data, so the blob's estimator reads exactly what it was fitted on).
//!
//! Rollouts, per round: every robot of the blob on every pool ground of the blob and on
//! courses of three grounds, the ground embedding chosen per episode — the true ground's
//! (switched at each boundary on a course), or a random ground's (so the estimator also
//! sees how the robot moves under a wrong embedding), or, from the second round on, the
//! estimate of the previous round's estimator (the states the controller will meet when it
//! picks the ground itself). Each step is labelled with the ground under the torso.
//! Every fifth episode is held out to measure accuracy.

use anyhow::{anyhow, bail, Context, Result};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use strider_runtime::blob::{EstimatorSpec, Policy, MAX_ESTIMATOR_LAYERS};
use strider_runtime::estimator::GroundWindow;
use strider_runtime::model::{forward, Workspace};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::family::{Pool, Task};

use crate::nn::{tanh_backward, tanh_inplace, Dense};

/// How an estimator is fitted.
#[derive(Clone, Debug)]
pub struct FitConfig {
    /// Control steps the estimator reads.
    pub window: u8,
    /// Its hidden layer widths.
    pub hidden: Vec<u16>,
    /// Weight of the past in the running average of its logits, in [0, 1).
    pub smoothing: f32,
    /// Episodes per robot and pool ground, per round.
    pub episodes: usize,
    /// Course episodes per robot, per round (three grounds in a random order).
    pub course_episodes: usize,
    /// Length of each course segment, metres.
    pub segment_m: f64,
    /// Rounds of rollouts; from the second on, a third of the episodes drive with the
    /// previous round's estimate.
    pub rounds: usize,
    /// Passes over the data per round.
    pub epochs: usize,
    /// Minibatch size.
    pub batch: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Seed of the rollouts, the course orders and the initial weights.
    pub seed: u64,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            window: 16,
            hidden: vec![64],
            smoothing: 0.9,
            episodes: 4,
            course_episodes: 8,
            segment_m: strider_sim::family::COURSE_SEGMENT_M,
            rounds: 2,
            epochs: 15,
            batch: 256,
            learning_rate: 1e-3,
            seed: 1,
        }
    }
}

/// Labelled estimator inputs: `labels.len()` rows of `width` values.
#[derive(Default)]
struct Dataset {
    width: usize,
    inputs: Vec<f32>,
    labels: Vec<u16>,
}

impl Dataset {
    fn len(&self) -> usize {
        self.labels.len()
    }
    fn extend(&mut self, other: Dataset) {
        self.inputs.extend(other.inputs);
        self.labels.extend(other.labels);
    }
}

/// Which ground embedding drives an episode.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Drive {
    /// The ground under the torso (switched at each boundary).
    Truth,
    /// One ground's row throughout.
    Fixed(u16),
    /// The estimator's estimate (the blob's).
    Estimate,
}

/// One rollout job: a task, its drive and whether it is held out.
struct Job {
    task: Task,
    robot: u16,
    ground: u16,
    schedule: Vec<(f64, u16)>,
    drive: Drive,
    seed: u64,
    held_out: bool,
}

/// Runs one episode of `policy` (which holds an estimator, perhaps untrained) and returns
/// its labelled estimator inputs.
fn rollout(policy: &Policy<'_>, job: &Job) -> Result<Dataset> {
    let mut env = Env::new(
        &job.task.robot,
        &job.task.ground,
        EnvConfig::of(&job.task.robot),
        job.seed,
    );
    let width = policy.manifest.estimator_input_len();
    let mut ds = Dataset {
        width,
        ..Dataset::default()
    };
    let mut ws = Box::new(Workspace::new());
    let mut window = Box::new(GroundWindow::new());
    let mut obs = env.reset();
    let mut action = vec![0.0f32; env.action_dim()];
    let mut row = vec![0.0f32; width];
    loop {
        let o: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let truth = strider_sim::ground::row_at(&job.schedule, env.state().qpos[0], job.ground);
        window
            .push(policy, &o, &action)
            .map_err(|e| anyhow!("estimator window: {e}"))?;
        if window.write_input(policy, job.robot, &mut row) != width {
            bail!("estimator input of {} values expected", width);
        }
        ds.inputs.extend_from_slice(&row);
        ds.labels.push(truth);
        let drive = match job.drive {
            Drive::Truth => truth,
            Drive::Fixed(g) => g,
            Drive::Estimate => window
                .estimate(policy, job.robot)
                .map_err(|e| anyhow!("estimator: {e}"))?,
        };
        forward(policy, &mut ws, &o, job.robot, drive, &mut action)
            .map_err(|e| anyhow!("runtime forward: {e}"))?;
        let act: Vec<f64> = action.iter().map(|&v| v as f64).collect();
        let info = env.step(&act)?;
        obs = env.observation();
        if info.end.is_some() {
            return Ok(ds);
        }
    }
}

/// The rollout jobs of round `round`: every robot of the blob in the pool's family on every
/// pool ground of the blob, and on courses of three of them.
fn jobs(policy: &Policy<'_>, pool: &Pool, cfg: &FitConfig, round: usize) -> Result<Vec<Job>> {
    let grounds: Vec<(u16, String)> = policy
        .manifest
        .grounds
        .iter()
        .filter(|g| is_pool_ground(policy, pool, g.id as usize))
        .map(|g| (g.id, g.name.to_string()))
        .collect();
    if grounds.len() < 2 {
        bail!("the blob names fewer than two of the pool's grounds: nothing to tell apart");
    }
    let mut rng = rand::rngs::SmallRng::seed_from_u64(cfg.seed ^ (round as u64) << 32);
    let mut out = Vec::new();
    let mut push = |task: Task, rng: &mut rand::rngs::SmallRng| -> Result<()> {
        let (robot, ground) = crate::tasks::task_ids(policy, &task)?;
        let schedule = crate::tasks::course_ids(policy, &task.course)?;
        let pick: f64 = rng.random();
        let drive = if round > 0 && pick < 1.0 / 3.0 {
            Drive::Estimate
        } else if pick < 2.0 / 3.0 {
            Drive::Truth
        } else {
            Drive::Fixed(grounds[rng.random_range(0..grounds.len())].0)
        };
        let index = out.len() as u64;
        out.push(Job {
            task,
            robot,
            ground,
            schedule,
            drive,
            // Apart from the evaluation seeds (`EVAL_SEED + k`).
            seed: cfg.seed.wrapping_mul(1_000_003) + 7_000_000 + 100_000 * round as u64 + index,
            held_out: index % 5 == 4,
        });
        Ok(())
    };
    for r in &policy.manifest.robots {
        if pool.family.by_name(r.name).is_none() {
            continue;
        }
        for (_, g) in &grounds {
            for _ in 0..cfg.episodes {
                push(task_of(pool, r.name, g)?, &mut rng)?;
            }
        }
        for _ in 0..cfg.course_episodes {
            let names: Vec<&str> = grounds.iter().map(|(_, n)| n.as_str()).collect();
            let task = random_course(pool, r.name, &names, cfg.segment_m, &mut rng)?;
            push(task, &mut rng)?;
        }
    }
    if out.is_empty() {
        bail!("no robot of the blob is in the pool's family");
    }
    Ok(out)
}

/// The task `robot` on the uniform `ground`.
fn task_of(pool: &Pool, robot: &str, ground: &str) -> Result<Task> {
    pool.task(&format!("{robot}:{ground}"))
        .map_err(anyhow::Error::msg)
}

/// `robot` on a course of three of `grounds` (all, if fewer) in a random order, each
/// `segment_m` long.
fn random_course(
    pool: &Pool,
    robot: &str,
    grounds: &[&str],
    segment_m: f64,
    rng: &mut rand::rngs::SmallRng,
) -> Result<Task> {
    let mut order = grounds.to_vec();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let name = order[..3.min(order.len())].join("-");
    let ground = pool.course(&name, segment_m).map_err(anyhow::Error::msg)?;
    let (robot_id, desc) = pool
        .family
        .by_name(robot)
        .cloned()
        .with_context(|| format!("no robot `{robot}`"))?;
    Ok(Task {
        name: format!("{robot}:{name}"),
        robot_id,
        ground_id: ground.id,
        robot: desc,
        course: pool.course_of(&ground),
        ground,
    })
}

/// The estimator's MLP as the trainer differentiates it.
struct Net {
    layers: Vec<Dense>,
    params: Vec<f32>,
}

impl Net {
    fn new(inputs: usize, hidden: &[u16], outputs: usize, seed: u64) -> Net {
        let mut len = 0;
        let mut width = inputs;
        let mut layers = Vec::new();
        for &h in hidden.iter().chain([&(outputs as u16)]) {
            layers.push(Dense::alloc(width, h as usize, &mut len));
            width = h as usize;
        }
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let mut params = vec![0.0f32; len];
        for l in &layers {
            let s = (1.0 / l.inputs as f32).sqrt();
            for w in &mut params[l.w..l.w + l.inputs * l.outputs] {
                *w = rng.random_range(-s..s);
            }
        }
        Net { layers, params }
    }

    /// Activations of `rows` inputs `x`: each layer's output (tanh but for the last).
    fn forward(&self, x: &[f32], rows: usize) -> Vec<Vec<f32>> {
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (k, l) in self.layers.iter().enumerate() {
            let input = if k == 0 { x } else { &acts[k - 1] };
            let mut y = vec![0.0f32; rows * l.outputs];
            l.forward_with(&self.params, None, input, rows, &mut y);
            if k + 1 < self.layers.len() {
                tanh_inplace(&mut y);
            }
            acts.push(y);
        }
        acts
    }

    /// Mean cross-entropy of the minibatch and its gradient into `grad`.
    fn gradient(&self, x: &[f32], labels: &[u16], grad: &mut [f32]) -> f64 {
        let rows = labels.len();
        let acts = self.forward(x, rows);
        let last = self.layers.len() - 1;
        let g = self.layers[last].outputs;
        let mut dy = acts[last].clone();
        let mut loss = 0.0f64;
        for (r, d) in dy.chunks_exact_mut(g).enumerate() {
            let max = d.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let sum: f32 = d.iter().map(|v| (v - max).exp()).sum();
            let y = labels[r] as usize;
            loss += (sum.ln() + max - d[y]) as f64;
            for (k, v) in d.iter_mut().enumerate() {
                let p = (*v - max).exp() / sum;
                *v = (p - if k == y { 1.0 } else { 0.0 }) / rows as f32;
            }
        }
        grad.fill(0.0);
        for k in (0..=last).rev() {
            let l = &self.layers[k];
            let input = if k == 0 { x } else { &acts[k - 1] };
            if k == 0 {
                l.backward(&self.params, input, &dy, rows, grad, None);
            } else {
                let mut dx = vec![0.0f32; rows * l.inputs];
                l.backward(&self.params, input, &dy, rows, grad, Some(&mut dx));
                tanh_backward(&acts[k - 1], &mut dx);
                dy = dx;
            }
        }
        loss / rows as f64
    }

    /// Makes the output rows `rows` constant and far below any other logit: grounds the
    /// estimator is never to name.
    fn never(&mut self, rows: &[usize]) {
        let Some(l) = self.layers.last().copied() else {
            return;
        };
        for &r in rows {
            self.params[l.w + r * l.inputs..l.w + (r + 1) * l.inputs].fill(0.0);
            self.params[l.b + r] = NEVER_LOGIT;
        }
    }

    /// Share of `ds`'s rows whose largest logit is their label.
    fn accuracy(&self, ds: &Dataset) -> f64 {
        if ds.len() == 0 {
            return f64::NAN;
        }
        let g = self.layers[self.layers.len() - 1].outputs;
        let mut right = 0usize;
        for (x, labels) in ds
            .inputs
            .chunks(4096 * ds.width)
            .zip(ds.labels.chunks(4096))
        {
            let acts = self.forward(x, labels.len());
            let logits = &acts[acts.len() - 1];
            for (row, &y) in logits.chunks_exact(g).zip(labels) {
                right += usize::from(argmax(row) == y as usize);
            }
        }
        right as f64 / ds.len() as f64
    }

    /// The tensors as the blob takes them: weight and bias of each layer in order.
    fn tensors(&self) -> Vec<Vec<f32>> {
        self.layers
            .iter()
            .flat_map(|l| {
                [
                    l.weight(&self.params).to_vec(),
                    l.bias(&self.params).to_vec(),
                ]
            })
            .collect()
    }
}

/// The logit of a ground the estimator never names.
const NEVER_LOGIT: f32 = -30.0;

/// Whether ground row `g` of the blob is a pool ground without segments (one the rollouts
/// label).
fn is_pool_ground(policy: &Policy<'_>, pool: &Pool, g: usize) -> bool {
    policy.manifest.grounds.get(g).is_some_and(|n| {
        pool.grounds
            .iter()
            .any(|p| p.name == n.name && p.segments.is_empty())
    })
}

/// The first index of the largest value (as the runtime picks).
fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (k, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = k;
        }
    }
    best
}

/// Adam over `epochs` passes of `ds` in shuffled minibatches.
fn train(net: &mut Net, ds: &Dataset, cfg: &FitConfig, rng: &mut rand::rngs::SmallRng) -> f64 {
    let n = ds.len();
    let mut order: Vec<usize> = (0..n).collect();
    let (mut m, mut v) = (
        vec![0.0f32; net.params.len()],
        vec![0.0f32; net.params.len()],
    );
    let mut grad = vec![0.0f32; net.params.len()];
    let mut x = Vec::with_capacity(cfg.batch * ds.width);
    let mut y = Vec::with_capacity(cfg.batch);
    let (b1, b2) = (0.9f64, 0.999f64);
    let mut t = 0i32;
    let mut loss = 0.0;
    for _ in 0..cfg.epochs {
        for i in (1..n).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let (mut sum, mut batches) = (0.0, 0);
        for chunk in order.chunks(cfg.batch) {
            x.clear();
            y.clear();
            for &i in chunk {
                x.extend_from_slice(&ds.inputs[i * ds.width..(i + 1) * ds.width]);
                y.push(ds.labels[i]);
            }
            sum += net.gradient(&x, &y, &mut grad);
            batches += 1;
            t += 1;
            let step = (cfg.learning_rate * (1.0 - b2.powi(t)).sqrt() / (1.0 - b1.powi(t))) as f32;
            crate::kernels::simd::adam(
                &mut net.params,
                &mut m,
                &mut v,
                &grad,
                None,
                b1 as f32,
                b2 as f32,
                step,
                1e-8,
            );
        }
        loss = sum / batches.max(1) as f64;
    }
    loss
}

/// What a fit measured, per round.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RoundReport {
    /// Labelled steps collected so far (training / held out).
    pub train_steps: usize,
    /// Held-out steps.
    pub held_out_steps: usize,
    /// Mean cross-entropy of the last epoch.
    pub loss: f64,
    /// Share of training steps named right.
    pub train_accuracy: f64,
    /// Share of held-out steps named right.
    pub held_out_accuracy: f64,
}

/// Fits an estimator to the policy in `blob` on `pool`'s grounds; returns the blob with the
/// estimator (format version 5) and each round's report. `progress` hears each round's.
pub fn fit(
    blob: &[u8],
    pool: &Pool,
    cfg: &FitConfig,
    mut progress: impl FnMut(usize, &RoundReport),
) -> Result<(Vec<u8>, Vec<RoundReport>)> {
    let base = Policy::from_bytes(blob).map_err(|e| anyhow!("{e}"))?;
    if cfg.hidden.len() > MAX_ESTIMATOR_LAYERS {
        bail!("an estimator has at most {MAX_ESTIMATOR_LAYERS} hidden layers");
    }
    let spec = EstimatorSpec {
        window: cfg.window,
        hidden: cfg.hidden.iter().copied().collect(),
        smoothing: cfg.smoothing,
    };
    let mut manifest = base.manifest.clone();
    manifest.estimator = Some(spec.clone());
    let width = manifest.estimator_input_len();
    let grounds = manifest.grounds.len();
    let mut net = Net::new(width, &cfg.hidden, grounds, cfg.seed);
    // Rows no rollout labels (a course's own row) are never named.
    let unlabelled: Vec<usize> = (0..grounds)
        .filter(|&g| !is_pool_ground(&base, pool, g))
        .collect();
    net.never(&unlabelled);
    let mut current = crate::blob_writer::with_estimator(&base, spec.clone(), &net.tensors())?;
    let (mut train_set, mut held_out) = (Dataset::default(), Dataset::default());
    train_set.width = width;
    held_out.width = width;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(cfg.seed.wrapping_add(17));
    let mut reports = Vec::new();
    for round in 0..cfg.rounds.max(1) {
        let (jobs, parts) = {
            let policy = Policy::from_bytes(&current).map_err(|e| anyhow!("{e}"))?;
            let jobs = jobs(&policy, pool, cfg, round)?;
            let parts: Vec<Result<Dataset>> =
                jobs.par_iter().map(|j| rollout(&policy, j)).collect();
            (jobs, parts)
        };
        for (job, part) in jobs.iter().zip(parts) {
            let part = part.with_context(|| format!("rollout on {}", job.task.name))?;
            if job.held_out {
                held_out.extend(part);
            } else {
                train_set.extend(part);
            }
        }
        let loss = train(&mut net, &train_set, cfg, &mut rng);
        net.never(&unlabelled);
        current = crate::blob_writer::with_estimator(&base, spec.clone(), &net.tensors())?;
        let report = RoundReport {
            train_steps: train_set.len(),
            held_out_steps: held_out.len(),
            loss,
            train_accuracy: net.accuracy(&train_set),
            held_out_accuracy: net.accuracy(&held_out),
        };
        progress(round, &report);
        reports.push(report);
    }
    Ok((current, reports))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blob_writer::{random_blob, Shape};

    /// The trainer's network and the runtime's estimator give the same logits for the same
    /// window: what is fitted is what runs.
    #[test]
    fn the_fitted_network_is_the_runtimes_estimator() {
        let pool = Pool::load_default().expect("pool");
        let robot = pool.family.robots[0].1.clone();
        let robots: Vec<String> = pool
            .family
            .robots
            .iter()
            .map(|r| r.1.name.clone())
            .collect();
        let grounds: Vec<String> = ["ice", "snow", "grass"].map(String::from).to_vec();
        let blob = random_blob(&robot, &Shape::gnn_compact(), &robots, &grounds, 3).expect("blob");
        let base = Policy::from_bytes(&blob).expect("valid");
        for hidden in [vec![], vec![12u16], vec![12, 6]] {
            let spec = EstimatorSpec {
                window: 3,
                hidden: hidden.iter().copied().collect(),
                smoothing: 0.0,
            };
            let mut manifest = base.manifest.clone();
            manifest.estimator = Some(spec.clone());
            let width = manifest.estimator_input_len();
            let net = Net::new(width, &hidden, grounds.len(), 9);
            let out =
                crate::blob_writer::with_estimator(&base, spec, &net.tensors()).expect("blob");
            let p = Policy::from_bytes(&out).expect("valid");
            let mut window = GroundWindow::new();
            let mut x = vec![0.0f32; width];
            for k in 0..5 {
                let obs: Vec<f32> = (0..11)
                    .map(|i| ((i * 5 + k * 3) % 7) as f32 * 0.4 - 1.0)
                    .collect();
                window.push(&p, &obs, &[0.1, -0.3, 0.5]).expect("push");
                let robot = (k % 3) as u16;
                let g = window.estimate(&p, robot).expect("estimate");
                assert_eq!(window.write_input(&p, robot, &mut x), width);
                let acts = net.forward(&x, 1);
                let logits = &acts[acts.len() - 1];
                for (a, b) in window.logits(&p).iter().zip(logits) {
                    assert!((a - b).abs() < 1e-4, "{hidden:?}: {a} vs {b}");
                }
                assert_eq!(g as usize, argmax(logits));
            }
        }
    }

    /// The cross-entropy gradient is the loss's: finite differences on a few parameters.
    #[test]
    fn the_gradient_is_the_losss() {
        let mut net = Net::new(6, &[5], 3, 4);
        let x: Vec<f32> = (0..4 * 6)
            .map(|i| ((i * 7) % 11) as f32 * 0.2 - 1.0)
            .collect();
        let labels = [0u16, 2, 1, 2];
        let mut grad = vec![0.0f32; net.params.len()];
        net.gradient(&x, &labels, &mut grad);
        let mut scratch = vec![0.0f32; net.params.len()];
        for i in [0, 7, 29, 31, net.params.len() - 1] {
            let h = 1e-2f32;
            net.params[i] += h;
            let up = net.gradient(&x, &labels, &mut scratch);
            net.params[i] -= 2.0 * h;
            let down = net.gradient(&x, &labels, &mut scratch);
            net.params[i] += h;
            let fd = (up - down) / (2.0 * h as f64);
            assert!(
                (fd - grad[i] as f64).abs() < 2e-3,
                "param {i}: {fd} vs {}",
                grad[i]
            );
        }
    }
}
