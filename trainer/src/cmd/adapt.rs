//! `strider adapt`: few-shot adaptation to a brand-new robot. The blob's network, its
//! embedding rows and its observation normaliser are loaded; the new robot's embedding row
//! starts at the mean of the others (or, with `--start-row best`, at whichever of that and
//! the pool's rows does best in short episodes on the new robot), with a fresh critic and
//! exploration noise, neither of which a blob holds. What else PPO may change is
//! [`Learn`]: nothing (every other robot's policy stays bit for bit), the policy head, or
//! every network weight, optionally pulled back toward the blob's values after each
//! iteration (`--anchor`); with `--algorithm td3` the same parts learn off-policy instead
//! ([`strider::td3`]). The result is the network with one more robot row, written as a new
//! blob.
//!
//! With `--compare-scratch` the same network is also trained from scratch on the same tasks
//! with the same budget, and both are evaluated (deterministic, the runtime's forward pass)
//! at the same env-step counts.

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use strider::eval::{episode, evaluate, EVAL_SEED};
use strider::files::{policy_of, read_blob, write_atomic};
use strider::model::{Model, Spec};
use strider::ppo::{Ppo, PpoConfig};
use strider::select::SELECT_SEED;
use strider::tasks::load_pool;
use strider::td3::{Td3, Td3Config};
use strider::train::TrainConfig;
use strider_runtime::blob::{ModelKind, Policy, ANY_ROW};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::family::{RobotFamily, Task};
use strider_sim::robot::RobotDesc;

/// Options of `adapt`.
#[derive(Args)]
pub struct AdaptArgs {
    /// The trained policy blob.
    #[arg(long)]
    pub(crate) policy: PathBuf,
    /// The new robot: a robot family file (sim/FORMATS.md); its only robot, or `--name`.
    #[arg(long)]
    pub(crate) robot: PathBuf,
    /// Which robot of the file, if it has several.
    #[arg(long)]
    pub(crate) name: Option<String>,
    /// Env-step budget.
    #[arg(long, value_parser = crate::cmd::positive::<u64>, default_value_t = 100_000)]
    pub(crate) steps: u64,
    /// The blob to write (the network with the new robot's row).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Grounds to adapt on, comma-separated (default: the pool's).
    #[arg(long)]
    pub(crate) grounds: Option<String>,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// Evaluate after these many env steps (comma-separated; the end is always evaluated).
    #[arg(
        long,
        value_delimiter = ',',
        value_parser = crate::cmd::positive::<u64>,
        default_value = "25000,50000,100000"
    )]
    pub(crate) eval_at: Vec<u64>,
    /// Evaluation episodes per ground.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 3)]
    pub(crate) eval_episodes: usize,
    /// Exploration noise σ of the adapted policy at the start (a blob has none).
    #[arg(long, value_parser = crate::cmd::positive_number, default_value_t = 0.3)]
    pub(crate) init_std: f64,
    /// Adam learning rate.
    #[arg(long, value_parser = crate::cmd::positive_number, default_value_t = 1e-3)]
    pub(crate) learning_rate: f64,
    /// KL-adaptive learning rate (the multitask recipe's rule) when positive: the rate starts
    /// at `--learning-rate` and after each iteration is divided by 1.5 if the iteration's
    /// mean approximate KL exceeded twice this target, multiplied by 1.5 if it stayed below
    /// half of it. 0: the rate anneals linearly to 0 over the budget (CleanRL's schedule).
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    pub(crate) kl_target: f64,
    /// Early stop of each PPO update on the KL (CleanRL's `target_kl`) when positive: the
    /// iteration's remaining epochs are skipped once an epoch's last minibatch has moved
    /// the policy by an approximate KL above this. 0: every epoch runs.
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    pub(crate) target_kl: f64,
    /// Pull toward the blob: after each PPO iteration every adapted weight the blob holds
    /// (not the new row, not σ) moves this fraction of the way back to its value in the
    /// blob — a decoupled penalty toward the shared weights. 0: off.
    #[arg(long, value_parser = crate::cmd::unit_fraction, default_value_t = 0.0)]
    pub(crate) anchor: f64,
    /// How the adapted (and the from-scratch) network learns.
    #[arg(long, value_enum, default_value_t = Algorithm::Ppo)]
    pub(crate) algorithm: Algorithm,
    /// With `--algorithm td3`: TD3+BC's α when positive — the actor's loss adds the mean
    /// squared distance of its actions from the blob's, the critic's term scaled by
    /// α / mean |Q|. 0: plain TD3.
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    pub(crate) bc_alpha: f64,
    /// What learns besides the new robot's embedding row (the critic and σ always do).
    #[arg(long, value_enum, default_value_t = Learn::Row)]
    pub(crate) learn: Learn,
    /// Env steps at the start in which only the fresh critic learns, the policy held as the
    /// blob has it (they count toward `--steps`).
    #[arg(long, default_value_t = 0)]
    pub(crate) critic_warmup: u64,
    /// During `--critic-warmup`, hold the policy in place with its Adam moments learning
    /// from its gradients instead of freezing it, so its first updates after the warm-up
    /// are of Adam's steady size rather than about the learning rate on every weight at once.
    #[arg(long)]
    pub(crate) warm_moments: bool,
    /// Hidden widths of a separate MLP critic on the observation and both embeddings (as
    /// `[net] critic` in training), for the adapted and the from-scratch network alike,
    /// comma-separated. Empty: the network's own value head (for gnn-embedding, a GNN).
    /// A blob holds no critic: either way it starts fresh.
    #[arg(long, value_delimiter = ',', value_parser = crate::cmd::positive::<usize>)]
    pub(crate) critic: Vec<usize>,
    /// Where the new robot's embedding row starts: the mean of the pool's rows (the blob's
    /// `any` row if it has one), or whichever of that and the pool's rows scores best on the
    /// new robot — one deterministic episode of at most `--search-horizon` steps per row and
    /// ground, whose env steps count toward `--steps`.
    #[arg(long, value_enum, default_value_t = StartRow::Mean)]
    pub(crate) start_row: StartRow,
    /// Longest episode of the `--start-row best` search, in control steps.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = SEARCH_HORIZON)]
    pub(crate) search_horizon: usize,
    /// Also train the same network from scratch on the same tasks, for comparison.
    #[arg(long)]
    pub(crate) compare_scratch: bool,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pub(crate) pool: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
}

/// The learning algorithm of `adapt`.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// PPO, on-policy: each iteration's samples serve one update and are dropped.
    #[default]
    Ppo,
    /// TD3, off-policy: every transition stays in a replay buffer and serves many updates
    /// of two fresh MLP critics (`--critic`, default 256, 256) and of the policy mean (the
    /// actor, at `--learning-rate`, after `--critic-warmup` env steps), explored with
    /// Gaussian noise of σ `--init-std`.
    Td3,
}

impl Algorithm {
    /// Whether this is the default.
    pub fn is_ppo(&self) -> bool {
        *self == Algorithm::Ppo
    }
}

/// What adaptation trains of the blob's network.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Learn {
    /// Only the new robot's embedding row: every other robot's policy stays bit for bit.
    Row,
    /// The row and the policy head (the per-joint decoder).
    Head,
    /// The row and every network weight; the other embedding rows stay as they are.
    All,
}

/// Where the new robot's embedding row starts.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum StartRow {
    /// The blob's `any` row, else the mean of the pool's rows.
    #[default]
    Mean,
    /// The best-scoring of the mean start and the pool's rows on the new robot, over short
    /// episodes on every ground.
    Best,
}

/// The `--start-row best` search's longest episode, in control steps: long enough to show
/// whether a row keeps the robot up and moving (at 200 the search preferred rows whose
/// robots fall soon after), short enough that the robots' early falls keep the whole
/// search near 10–14k env steps for a 20-robot pool on four grounds.
pub const SEARCH_HORIZON: usize = 400;

/// [`RowSearch::row`] when the search keeps the `--start-row mean` start.
pub const START_CANDIDATE: &str = "mean";

impl StartRow {
    /// Whether this is the default.
    pub fn is_mean(&self) -> bool {
        *self == StartRow::Mean
    }
}

/// What the `--start-row best` search found.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RowSearch {
    /// The pool robot whose row the new robot starts from, or [`START_CANDIDATE`].
    pub row: String,
    /// Its mean return over the grounds' search episodes.
    pub mean_return: f64,
    /// Env steps the search ran (part of the budget).
    pub env_steps: u64,
}

/// One evaluation on a learning curve.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Mark {
    /// Env steps trained.
    pub env_steps: u64,
    /// Mean return over the tasks.
    pub mean_return: f64,
    /// Per task, its mean return.
    pub tasks: Vec<TaskReturn>,
}

/// One task's mean return.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TaskReturn {
    /// `ROBOT:GROUND`.
    pub task: String,
    /// Mean return over the evaluation episodes.
    pub mean_return: f64,
}

/// What an adaptation measured.
pub struct Outcome {
    /// The new robot.
    pub robot: String,
    /// The policy's kind.
    pub model: ModelKind,
    /// The grounds it adapted on.
    pub grounds: Vec<String>,
    /// The adapted policy's curve.
    pub adapted: Vec<Mark>,
    /// The same network's from scratch (with `--compare-scratch`).
    pub scratch: Option<Vec<Mark>>,
    /// The start-row search (with `--start-row best`).
    pub search: Option<RowSearch>,
    /// Robot rows of the written blob.
    pub robots: usize,
}

/// `ppo`'s current policy as a blob with the note `note`.
fn export_now(
    ppo: &Ppo,
    robots: &[String],
    grounds: &[String],
    tasks: &[Task],
    note: &str,
) -> Result<Vec<u8>> {
    ppo.model.export(
        &ppo.learner.params,
        &ppo.obs_norm(),
        robots,
        grounds,
        strider::blob_writer::control_period_us(
            &tasks.first().context("no task to evaluate")?.robot,
        ),
        note,
    )
}

/// `ppo`'s current policy, exported as a blob, evaluated on `tasks`.
fn eval_now(
    ppo: &Ppo,
    robots: &[String],
    grounds: &[String],
    tasks: &[Task],
    episodes: usize,
) -> Result<(Mark, Vec<u8>)> {
    let note = format!("strider adapt, {} env steps", ppo.learner.env_steps);
    let blob = export_now(ppo, robots, grounds, tasks, &note)?;
    let ev = {
        let policy = Policy::from_bytes(&blob).map_err(|e| anyhow::anyhow!("{e}"))?;
        evaluate(&policy, tasks, episodes, EVAL_SEED)?
    };
    let mark = Mark {
        env_steps: ppo.learner.env_steps,
        mean_return: ev.iter().map(|e| e.mean_return).sum::<f64>() / ev.len().max(1) as f64,
        tasks: ev
            .into_iter()
            .map(|e| TaskReturn {
                task: e.task,
                mean_return: e.mean_return,
            })
            .collect(),
    };
    Ok((mark, blob))
}

/// Trains `ppo` to its budget, evaluating at `marks`; returns the curve and the final
/// blob. `advance` runs one unit of training (a PPO iteration, a TD3 env step) and says
/// whether the budget is spent. `offset` env steps ran before `ppo`'s first (a start-row
/// search): they count on the curve and toward the marks.
#[allow(clippy::too_many_arguments)]
fn run_marks(
    ppo: &mut Ppo,
    offset: u64,
    marks: &[u64],
    robots: &[String],
    grounds: &[String],
    tasks: &[Task],
    episodes: usize,
    label: &str,
    mut advance: impl FnMut(&mut Ppo) -> Result<bool>,
) -> Result<(Vec<Mark>, Vec<u8>)> {
    let mut out = Vec::new();
    let mut next = 0;
    let (mut start, _) = eval_now(ppo, robots, grounds, tasks, episodes)?;
    start.env_steps += offset;
    eprintln!(
        "{label}: {offset} env steps, mean return {:.1}",
        start.mean_return
    );
    out.push(start);
    let mut blob = Vec::new();
    loop {
        let last = advance(ppo)?;
        let steps = ppo.learner.env_steps + offset;
        if next < marks.len() && steps >= marks[next] || last {
            while next < marks.len() && steps >= marks[next] {
                next += 1;
            }
            let (mut mark, b) = eval_now(ppo, robots, grounds, tasks, episodes)?;
            mark.env_steps += offset;
            eprintln!(
                "{label}: {steps} env steps, mean return {:.1}",
                mark.mean_return
            );
            out.push(mark);
            blob = b;
        }
        if last {
            return Ok((out, blob));
        }
    }
}

/// One PPO iteration as [`run_marks`] advances: with `warmup = (steps, mask)`,
/// `ppo.frozen` becomes `mask` and the held parameters are released once that many env
/// steps have run; `anchor` pulls the weights back toward the blob's after the iteration.
fn ppo_iteration(
    ppo: &mut Ppo,
    warmup: &mut Option<(u64, Option<Vec<bool>>)>,
    anchor: Option<&Anchor>,
    label: &str,
) -> Result<bool> {
    if let Some((until, _)) = warmup {
        if ppo.learner.env_steps >= *until {
            ppo.thaw(warmup.take().and_then(|(_, mask)| mask));
            ppo.hold(None);
        }
    }
    let m = ppo.iterate();
    if !m.policy_loss.is_finite() {
        bail!("{label}: non-finite loss at iteration {}", m.iteration);
    }
    if let Some(anchor) = anchor {
        anchor.pull(&mut ppo.learner.params);
    }
    Ok(ppo.learner.iteration >= ppo.total_iterations())
}

/// TD3's settings from the command line: the actor's rate is `--learning-rate`, its
/// exploration σ `--init-std`, the critics' widths `--critic` (256, 256 unless given) and
/// the actor starts after `--critic-warmup` env steps.
fn td3_config(a: &AdaptArgs) -> Result<Td3Config> {
    let ppo_only = [
        (a.warm_moments, "--warm-moments"),
        (a.kl_target > 0.0, "--kl-target"),
        (a.target_kl > 0.0, "--target-kl"),
        (a.anchor > 0.0, "--anchor"),
    ];
    if let Some((_, flag)) = ppo_only.iter().find(|(set, _)| *set) {
        bail!("{flag} is a PPO setting: drop it or use --algorithm ppo");
    }
    let mut cfg = Td3Config {
        actor_lr: a.learning_rate,
        explore_std: a.init_std as f32,
        actor_starts: a.critic_warmup,
        bc_alpha: a.bc_alpha,
        ..Td3Config::default()
    };
    if !a.critic.is_empty() {
        cfg.critic_widths = a.critic.clone();
    }
    Ok(cfg)
}

/// Runs `adapt`.
pub fn run(a: AdaptArgs) -> Result<()> {
    let o = adapt(&a)?;
    print_report(&a, &o)
}

/// Adapts `a.policy` to `a.robot` (and trains from scratch with `a.compare_scratch`),
/// writes the adapted blob to `a.out` and returns the curves.
pub(crate) fn adapt(a: &AdaptArgs) -> Result<Outcome> {
    let td3_cfg = match a.algorithm {
        Algorithm::Td3 => Some(td3_config(a)?),
        Algorithm::Ppo if a.bc_alpha > 0.0 => {
            bail!("--bc-alpha is a TD3 setting: drop it or use --algorithm td3")
        }
        Algorithm::Ppo => None,
    };
    if a.warm_moments && a.critic_warmup == 0 {
        bail!("--warm-moments holds the policy during the critic warm-up: give --critic-warmup N");
    }
    let bytes = read_blob(&a.policy)?;
    let policy = policy_of(&a.policy, &bytes)?;
    let pool = load_pool(a.pool.as_deref())?;
    // The family's errors name the file.
    let family = RobotFamily::load(&a.robot)?;
    let robot = pick_robot(a, &family)?;
    let m = &policy.manifest;
    check_new_robot(&policy, &robot)?;
    let mut robots: Vec<String> = m.robots.iter().map(|r| r.name.to_string()).collect();
    let grounds: Vec<String> = m.grounds.iter().map(|g| g.name.to_string()).collect();
    let new_row = robots.len();
    robots.push(robot.name.clone());
    let ground_names: Vec<String> = match &a.grounds {
        Some(s) => s.split(',').map(str::to_owned).collect(),
        None => pool.file.pool_grounds.clone(),
    };
    let tasks = tasks_of(&robot, new_row, &ground_names, &pool, &policy)?;
    let marks = a.eval_at.clone();
    let mut spec = spec_of(&policy, &robot, robots.len(), grounds.len());
    spec.critic = a.critic.clone();
    let mut tc = TrainConfig {
        method: strider::train::Method::GnnEmbedding,
        steps: a.steps,
        seed: a.seed,
        ..TrainConfig::default()
    };
    tc.ppo = PpoConfig {
        num_envs: 2 * tasks.len(),
        num_steps: 1024 / tasks.len().max(1),
        learning_rate: a.learning_rate,
        kl_target: a.kl_target,
        target_kl: a.target_kl,
        obs_clip: m.obs_clip as f64,
        ..PpoConfig::cleanrl()
    };

    // The adapted learner: imported, frozen but for the new row, the critic and σ.
    let learner = |steps: u64| -> Result<Ppo> {
        let (batch, world_tasks) = strider::train::worlds(&tasks, &tc);
        let mut ppo = Ppo::new(
            Model::new(spec.clone()),
            tc.ppo.clone(),
            batch,
            world_tasks,
            a.seed,
            steps,
        );
        start_from_blob(&mut ppo, &policy, new_row, a.init_std, a.learn)?;
        Ok(ppo)
    };
    let mut ppo = learner(a.steps)?;
    let search = match a.start_row {
        StartRow::Mean => None,
        StartRow::Best => {
            let found = search_start_row(&mut ppo, &robots, &grounds, &tasks, a.search_horizon)?;
            if found.env_steps >= a.steps {
                bail!(
                    "the start-row search ran {} env steps of the {} budget: raise --steps or lower --search-horizon",
                    found.env_steps,
                    a.steps
                );
            }
            let row = ppo.learner.params[ppo.model.robot_row(new_row)].to_vec();
            ppo = learner(a.steps - found.env_steps)?;
            let at = ppo.model.robot_row(new_row);
            ppo.learner.params[at].copy_from_slice(&row);
            eprintln!(
                "start row: {}'s (mean return {:.1} over {} env steps of search)",
                found.row, found.mean_return, found.env_steps
            );
            Some(found)
        }
    };
    let offset = search.as_ref().map_or(0, |f| f.env_steps);
    let (adapted, blob) = match &td3_cfg {
        None => {
            let anchor = (a.anchor > 0.0).then(|| Anchor::of(&ppo, new_row, a.anchor));
            let anchor = anchor.as_ref();
            let mut warmup = (a.critic_warmup > 0).then(|| {
                if a.warm_moments {
                    ppo.hold(Some(ppo.model.actor_mask()));
                    return (a.critic_warmup, ppo.frozen.clone());
                }
                let after = ppo.frozen.replace(ppo.model.actor_mask());
                (a.critic_warmup, after)
            });
            run_marks(
                &mut ppo,
                offset,
                &marks,
                &robots,
                &grounds,
                &tasks,
                a.eval_episodes,
                "adapt",
                |ppo| ppo_iteration(ppo, &mut warmup, anchor, "adapt"),
            )?
        }
        Some(cfg) => {
            let mut td3 = Td3::new(&ppo, new_row, cfg.clone(), a.seed)?;
            let budget = a.steps - offset;
            run_marks(
                &mut ppo,
                offset,
                &marks,
                &robots,
                &grounds,
                &tasks,
                a.eval_episodes,
                "adapt",
                |ppo| {
                    td3.step(ppo)?;
                    Ok(ppo.learner.env_steps >= budget)
                },
            )?
        }
    };
    write_atomic(&a.out, &blob)?;

    let scratch = if a.compare_scratch {
        let (batch, world_tasks) = strider::train::worlds(&tasks, &tc);
        let mut s = tc.ppo.clone();
        s.learning_rate = PpoConfig::cleanrl().learning_rate;
        let mut ppo = Ppo::new(
            Model::new(spec.clone()),
            s,
            batch,
            world_tasks,
            a.seed,
            a.steps,
        );
        let (curve, _) = match &td3_cfg {
            None => run_marks(
                &mut ppo,
                0,
                &marks,
                &robots,
                &grounds,
                &tasks,
                a.eval_episodes,
                "scratch",
                |ppo| ppo_iteration(ppo, &mut None, None, "scratch"),
            )?,
            Some(cfg) => {
                // TD3 keeps its normaliser fixed: from scratch it takes the blob's too.
                strider::init::import_normaliser(&mut ppo, &policy)?;
                let mut td3 = Td3::new(&ppo, new_row, cfg.clone(), a.seed)?;
                run_marks(
                    &mut ppo,
                    0,
                    &marks,
                    &robots,
                    &grounds,
                    &tasks,
                    a.eval_episodes,
                    "scratch",
                    |ppo| {
                        td3.step(ppo)?;
                        Ok(ppo.learner.env_steps >= a.steps)
                    },
                )?
            }
        };
        Some(curve)
    } else {
        None
    };
    Ok(Outcome {
        robot: robot.name,
        model: m.arch.model,
        grounds: ground_names,
        adapted,
        scratch,
        search,
        robots: robots.len(),
    })
}

/// Tries the mean start and each of the pool's robot rows (not `any`) as the new robot's:
/// one deterministic episode of at most `horizon` control steps per ground, the episode
/// seeds apart from the evaluation's. Leaves the best row (by mean return over the grounds) in the new
/// robot's place in `ppo` and says which it was and what the search cost.
fn search_start_row(
    ppo: &mut Ppo,
    robots: &[String],
    grounds: &[String],
    tasks: &[Task],
    horizon: usize,
) -> Result<RowSearch> {
    let new_row = robots.len() - 1;
    let new = ppo.model.robot_row(new_row);
    // The candidates: the start `--start-row mean` takes (the new row as it is), then
    // every pool robot's row.
    let start = ppo.learner.params[new.clone()].to_vec();
    let candidates = std::iter::once((START_CANDIDATE.to_owned(), start)).chain(
        robots[..new_row]
            .iter()
            .enumerate()
            .filter(|(_, name)| *name != ANY_ROW)
            .map(|(r, name)| {
                (
                    name.clone(),
                    ppo.learner.params[ppo.model.robot_row(r)].to_vec(),
                )
            }),
    );
    let candidates: Vec<(String, Vec<f32>)> = candidates.collect();
    let mut best: Option<(f64, usize)> = None;
    let mut env_steps = 0u64;
    for (k, (_, row)) in candidates.iter().enumerate() {
        ppo.learner.params[new.clone()].copy_from_slice(row);
        let blob = export_now(
            ppo,
            robots,
            grounds,
            tasks,
            "strider adapt, start-row search",
        )?;
        let policy = Policy::from_bytes(&blob).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut total = 0.0;
        for task in tasks {
            let (robot, ground) = strider::tasks::task_ids(&policy, task)?;
            let cfg = EnvConfig {
                max_episode_steps: horizon,
                ..EnvConfig::of(&task.robot)
            };
            let mut env = Env::new(&task.robot, &task.ground, cfg, SELECT_SEED);
            let (ret, len) = episode(&policy, &mut env, robot, ground, &[])?;
            total += ret;
            env_steps += len as u64;
        }
        let mean = total / tasks.len().max(1) as f64;
        if best.is_none_or(|(b, _)| mean > b) {
            best = Some((mean, k));
        }
    }
    let (mean_return, k) = best.context("no row to start from")?;
    ppo.learner.params[new].copy_from_slice(&candidates[k].1);
    Ok(RowSearch {
        row: candidates[k].0.clone(),
        mean_return,
        env_steps,
    })
}

/// The robot to adapt to: `--name` in the family file, or its only robot.
fn pick_robot(a: &AdaptArgs, family: &RobotFamily) -> Result<RobotDesc> {
    Ok(match &a.name {
        Some(n) => family
            .robots
            .iter()
            .find(|(_, r)| &r.name == n)
            .map(|(_, r)| r.clone())
            .with_context(|| format!("{}: no robot `{n}`", a.robot.display()))?,
        None => match family.robots.as_slice() {
            [(_, r)] => r.clone(),
            _ => bail!(
                "{}: {} robots; choose one with --name",
                a.robot.display(),
                family.robots.len()
            ),
        },
    })
}

/// The new robot on each of `grounds`, its embedding at row `new_row`.
fn tasks_of(
    robot: &RobotDesc,
    new_row: usize,
    grounds: &[String],
    pool: &strider_sim::family::Pool,
    policy: &Policy<'_>,
) -> Result<Vec<Task>> {
    let mut tasks = Vec::new();
    for g in grounds {
        let ground = pool
            .grounds
            .iter()
            .find(|x| &x.name == g)
            .cloned()
            .with_context(|| format!("unknown ground `{g}`"))?;
        let ground_id = policy
            .ground_id(g)
            .with_context(|| format!("the blob has no ground `{g}`"))?;
        tasks.push(Task {
            name: format!("{}:{g}", robot.name),
            robot_id: new_row as u32,
            ground_id: ground_id as u32,
            robot: robot.clone(),
            ground,
            course: Vec::new(),
        });
    }
    Ok(tasks)
}

/// Loads the blob's policy and normaliser into `ppo`, starts the new robot's row at the
/// blob's `any` row (else the mean of the others) and the exploration noise at `init_std`,
/// and freezes everything the blob holds but that row.
fn start_from_blob(
    ppo: &mut Ppo,
    policy: &Policy<'_>,
    new_row: usize,
    init_std: f64,
    learn: Learn,
) -> Result<()> {
    let p = &mut ppo.learner.params;
    ppo.model.import_policy(p, policy)?;
    let re = policy.manifest.arch.robot_embed as usize;
    let old = ppo.model.robot_row(0).start;
    let new = ppo.model.robot_row(new_row).start;
    // A blob trained with embedding dropout has a row for a robot it is not told: the
    // new robot starts there; otherwise at the mean of the pool's rows.
    let any = policy
        .manifest
        .robots
        .iter()
        .position(|r| r.name == ANY_ROW);
    for k in 0..re {
        p[new + k] = match any {
            Some(row) => p[old + row * re + k],
            None => (0..new_row).map(|r| p[old + r * re + k]).sum::<f32>() / new_row.max(1) as f32,
        };
    }
    let ls = ppo.model.layout_log_std();
    for v in &mut p[ls..ls + ppo.model.spec.joints] {
        *v = (init_std as f32).ln();
    }
    strider::init::import_normaliser(ppo, policy)?;
    ppo.frozen = Some(learnable(&ppo.model, new_row, learn));
    Ok(())
}

/// The blob's weights that adaptation pulls the adapted ones back toward (`--anchor`).
struct Anchor {
    /// Indices into the parameters: every weight the blob holds but the new robot's row.
    at: Vec<usize>,
    /// Their values in the blob.
    values: Vec<f32>,
    /// The fraction of the way back per iteration.
    rate: f32,
}

impl Anchor {
    /// The anchor of `ppo`'s parameters as they are now (the blob's, before any update).
    fn of(ppo: &Ppo, new_row: usize, rate: f64) -> Anchor {
        let mut mask = ppo.model.policy_mask();
        mask[ppo.model.robot_row(new_row)].fill(false);
        let at: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
        let values = at.iter().map(|&i| ppo.learner.params[i]).collect();
        Anchor {
            at,
            values,
            rate: rate as f32,
        }
    }

    /// Moves every anchored weight `rate` of the way back to the blob's value (frozen
    /// weights have not moved, so they stay bit for bit).
    fn pull(&self, params: &mut [f32]) {
        for (&i, &v) in self.at.iter().zip(&self.values) {
            let p = &mut params[i];
            // Written from the anchor so that a rate of 1 restores it exactly.
            *p = v + (1.0 - self.rate) * (*p - v);
        }
    }
}

/// The frozen-parameter mask of `learn`: the blob's parameters are frozen but for the new
/// robot's row and, for `Head` and `All`, the network weights named.
fn learnable(model: &Model, new_row: usize, learn: Learn) -> Vec<bool> {
    let mut frozen = model.policy_mask();
    let thaw = match learn {
        Learn::Row => None,
        Learn::Head => Some(model.policy_head_mask()),
        Learn::All => {
            // Every policy weight but the embedding tables.
            let mut m = model.policy_mask();
            m[model.embedding_tables()]
                .iter_mut()
                .for_each(|v| *v = false);
            Some(m)
        }
    };
    if let Some(thaw) = thaw {
        for (f, t) in frozen.iter_mut().zip(thaw) {
            *f &= !t;
        }
    }
    for i in model.robot_row(new_row) {
        frozen[i] = false;
    }
    frozen
}

/// Prints the adapted (and from-scratch) returns at each mark, as text or JSON.
fn print_report(a: &AdaptArgs, o: &Outcome) -> Result<()> {
    let kind = strider::train::Method::of_kind(o.model).name();
    let report = json!({
        "policy": a.policy, "robot": o.robot, "method": kind, "grounds": o.grounds,
        "algorithm": a.algorithm, "learn": a.learn, "critic": a.critic, "critic_warmup": a.critic_warmup, "warm_moments": a.warm_moments,
        "learning_rate": a.learning_rate, "kl_target": a.kl_target, "target_kl": a.target_kl, "anchor": a.anchor, "start_row": a.start_row,
        "search": o.search,
        "steps": a.steps, "seed": a.seed, "eval_episodes": a.eval_episodes,
        "adapted": o.adapted, "scratch": o.scratch, "out": a.out,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let what = match a.learn {
        Learn::Row => "its embedding row",
        Learn::Head => "its embedding row and the policy head",
        Learn::All => "its embedding row and every network weight",
    };
    println!(
        "adapting `{}` ({kind}) to `{}` on {}: {what} learn",
        a.policy.display(),
        o.robot,
        o.grounds.join(", ")
    );
    println!(
        "{:>10} {:>14} {:>14}",
        "env steps", "adapted", "from scratch"
    );
    for (k, m) in o.adapted.iter().enumerate() {
        let sc = o
            .scratch
            .as_ref()
            .and_then(|c| c.get(k))
            .map_or("-".to_string(), |s| format!("{:.1}", s.mean_return));
        println!("{:>10} {:>14.1} {sc:>14}", m.env_steps, m.mean_return);
    }
    println!("wrote {} ({} robots)", a.out.display(), o.robots);
    Ok(())
}

/// Whether `policy` can take `robot` as a new embedding row.
fn check_new_robot(policy: &Policy<'_>, robot: &RobotDesc) -> Result<()> {
    let m = &policy.manifest;
    if !m.arch.model.uses_robot() {
        bail!(
            "a {} policy has no robot embedding to adapt",
            strider::train::Method::of_kind(m.arch.model).name()
        );
    }
    if robot.num_joints() != m.arch.action_dim as usize {
        bail!(
            "`{}` has {} joints, the policy drives {}",
            robot.name,
            robot.num_joints(),
            m.arch.action_dim
        );
    }
    if policy.robot_id(&robot.name).is_some() {
        bail!(
            "the blob already has a robot `{}`; the new one needs a new name",
            robot.name
        );
    }
    Ok(())
}

/// The blob's network for `robot`'s graph, with `robots` and `grounds` embedding rows.
fn spec_of(policy: &Policy<'_>, robot: &RobotDesc, robots: usize, grounds: usize) -> Spec {
    let m = &policy.manifest;
    let graph = robot.graph();
    Spec {
        kind: m.arch.model,
        joints: robot.num_joints(),
        hidden: m.arch.hidden as usize,
        rounds: m.arch.rounds as usize,
        layers: m.arch.layers.iter().map(|&l| l as usize).collect(),
        robot_embed: m.arch.robot_embed as usize,
        env_embed: m.arch.env_embed as usize,
        update_layers: m.arch.update_layers as usize,
        node_embed: m.arch.node_embed as usize,
        node_rows: 0,
        critic: Vec::new(),
        robots,
        grounds,
        edges: graph.edges.clone(),
        slots: graph.slots.clone(),
    }
}
