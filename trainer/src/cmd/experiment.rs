//! `strider experiment multitask|transfer`: the paper's experiments (section IV), one command
//! each, resumable. Every (method, seed) is an ordinary training run under `DIR/runs/`
//! (what `strider train` writes), continued from its checkpoint when the command is run
//! again; evaluations are cached next to each run; the tables and figures are rebuilt from
//! them at the end.
//!
//! - multitask: Table I — per method, the mean over seeds of Avg.Bottom5, Avg.Top5 and
//!   Ratio.Avg = Bottom5 / Top5 of the per-task returns on the training tasks, each from the
//!   final checkpoint (the same iteration for every method: the same env-step budget and
//!   samples per iteration) or, with `export = "selected"`, each run's best snapshot,
//!   evaluated with the runtime's deterministic forward pass; and
//!   the learning curves (Fig. 4: mean return against iteration per method; Fig. 5: one
//!   panel per task).
//! - morphology ([`morphology`]): one policy across skeletons against one per skeleton.
//! - transfer: Table II — zero-shot return and episode length on the unseen robot × ground
//!   combinations against the training ones, from the exported blobs.

mod ablations;
mod adapt;
mod morphology;
mod robustness;
mod specialists;
mod terrain;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use strider::distill::DistillConfig;
use strider::eval::{evaluate, TaskEval, EVAL_SEED};
use strider::files::write_atomic;
use strider::init::InitConfig;
use strider::plot::{smooth, Line};
use strider::ppo::PpoConfig;
use strider::score::{ground_of, paired, Scores, Specialists, Summary, TaskReturns};
use strider::select::Export;
use strider::tasks::load_pool;
use strider::tasks::resolve_tasks;
use strider::train::{train, Method, NetConfig, TrainConfig};

/// The experiments.
#[derive(Subcommand)]
pub enum ExperimentCommand {
    /// Table I and the learning curves: every method on the training tasks, several seeds.
    Multitask(ExperimentArgs),
    /// Table II: zero-shot transfer to the unseen robot × ground combinations.
    Transfer(ExperimentArgs),
    /// Specialists: one single-task PPO run per task and seed, each evaluated as the
    /// multitask policies are — what training one policy per robot and ground reaches.
    Specialists(specialists::SpecialistsArgs),
    /// Training-recipe ablations: variants of one configuration on the same seeds, scored
    /// against the specialists and compared with a baseline variant by paired differences.
    Ablations(ablations::AblationArgs),
    /// Policies over a lossy bus: in-process HIL under a grid of dropped, corrupted,
    /// delayed and jittered frames, each return against the clean link's.
    Robustness(robustness::RobustnessArgs),
    /// Few-shot adaptation to robots outside the family: adapted from a multitask blob
    /// against the same network from scratch and each robot's specialists.
    Adapt(adapt::AdaptExperimentArgs),
    /// One GNN-embedding policy across several skeletons against one per skeleton at the
    /// same total budget, scored per skeleton against its specialists, seen and unseen.
    Morphology(morphology::MorphologyArgs),
    /// Terrain transitions: courses of ground segments, each policy's ground embedding
    /// switched at each boundary by the task-select message, against the best single
    /// embedding held throughout and a ground-blind baseline (in-process HIL).
    Terrain(terrain::TerrainArgs),
    /// Two sets of `experiment terrain` outputs paired row by row (robot, course, seed):
    /// switched − best fixed and the switched return, this − that, with intervals.
    TerrainPaired(terrain::TerrainPairedArgs),
}

/// Options of both experiments.
#[derive(Args)]
pub struct ExperimentArgs {
    /// The experiment's configuration (TOML; see configs/paper-*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Output directory; running again continues what is there.
    #[arg(long)]
    out: PathBuf,
    /// The small variant of the config's `[quick]` section (for CI: minutes, not hours).
    #[arg(long)]
    quick: bool,
    /// Reuse the runs of other experiments' outputs (e.g. transfer from multitask's `DIR`;
    /// several after the flag, or the flag repeated, are searched in order): a finished run
    /// there with the same configuration — the run of the same name, else any run under its
    /// `runs/` — is used instead of training anew.
    #[arg(long, num_args = 1..)]
    runs_from: Vec<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    quiet: bool,
    /// End this invocation after this many training iterations of the current run (its
    /// checkpoint is written); the same command continues it.
    #[arg(long, value_parser = crate::cmd::positive::<u64>)]
    stop_after_iterations: Option<u64>,
}

/// The `[quick]` overrides.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuickConfig {
    /// Env steps per method and seed.
    pub steps: u64,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Evaluation episodes per task.
    pub eval_episodes: usize,
}

impl Default for QuickConfig {
    fn default() -> Self {
        QuickConfig {
            steps: 8192,
            seeds: vec![1, 2],
            eval_episodes: 1,
        }
    }
}

/// An experiment's configuration file.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// Methods compared.
    pub methods: Vec<Method>,
    /// Seeds per method.
    pub seeds: Vec<u64>,
    /// Env-step budget per method and seed.
    pub steps: u64,
    /// Training tasks (selectors as `strider train --tasks`).
    pub tasks: Vec<String>,
    /// Evaluation episodes per task.
    pub eval_episodes: usize,
    /// Pool file (default: the shipped pool).
    pub pool: Option<PathBuf>,
    /// `specialists.json` files (`strider experiment specialists`) covering the evaluated
    /// tasks: the tables then give the specialist-normalised score.
    pub specialists: Vec<PathBuf>,
    /// Network sizes.
    pub net: NetConfig,
    /// Per method, `[net]` keys that replace the experiment's for that method's runs
    /// (`[net_by_method.mlp]` with `critic = []`): each method at the sizes that suit it.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub net_by_method: BTreeMap<String, toml::Table>,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// Distillation from per-task teachers, for every method's runs.
    pub distill: DistillConfig,
    /// Where every run starts (a fresh network unless it names a policy blob).
    pub init: InitConfig,
    /// Snapshots each run keeps for selection (`snapshots` of `strider train`).
    pub snapshots: usize,
    /// Which blob of each run is evaluated: `final` (`policy.blob`) or `selected` (the best
    /// snapshot on the run's own tasks, scored against `specialists` when they cover them,
    /// else by the mean return, as `strider select`).
    pub export: Export,
    /// The `--quick` variant.
    pub quick: QuickConfig,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            methods: vec![
                Method::GnnEmbedding,
                Method::MlpEmbedding,
                Method::Mlp,
                Method::HcpI,
            ],
            seeds: vec![1, 2, 3],
            steps: 5_000_000,
            tasks: vec!["train".into()],
            eval_episodes: 5,
            pool: None,
            specialists: Vec::new(),
            net: NetConfig::default(),
            net_by_method: BTreeMap::new(),
            ppo: PpoConfig::default(),
            distill: DistillConfig::default(),
            init: InitConfig::default(),
            snapshots: 0,
            export: Export::Final,
            quick: QuickConfig::default(),
        }
    }
}

/// A method's name as in configs and on the command line.
fn method_name(m: Method) -> String {
    m.name().to_owned()
}

/// Runs an experiment subcommand.
pub fn run(cmd: ExperimentCommand) -> Result<()> {
    match cmd {
        ExperimentCommand::Multitask(a) => multitask(a),
        ExperimentCommand::Transfer(a) => transfer(a),
        ExperimentCommand::Specialists(a) => specialists::run(a),
        ExperimentCommand::Ablations(a) => ablations::run(a),
        ExperimentCommand::Robustness(a) => robustness::run(a),
        ExperimentCommand::Adapt(a) => adapt::run(a),
        ExperimentCommand::Morphology(a) => morphology::run(a),
        ExperimentCommand::Terrain(a) => terrain::run_terrain(a),
        ExperimentCommand::TerrainPaired(a) => terrain::run_terrain_paired(a),
    }
}

/// What a configuration resolves to, with `--quick` applied.
pub(crate) fn load(a: &ExperimentArgs) -> Result<ExperimentConfig> {
    let text = std::fs::read_to_string(&a.config)
        .with_context(|| format!("cannot read {}", a.config.display()))?;
    let mut cfg: ExperimentConfig = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: {}", a.config.display(), e.to_string().trim_end()))?;
    if a.quick {
        cfg.steps = cfg.quick.steps;
        cfg.seeds = cfg.quick.seeds.clone();
        cfg.eval_episodes = cfg.quick.eval_episodes;
    }
    if cfg.methods.is_empty() || cfg.seeds.is_empty() || cfg.steps == 0 {
        bail!(
            "{}: needs at least one method, one seed and a positive step budget",
            a.config.display()
        );
    }
    if cfg.eval_episodes == 0 {
        bail!("{}: eval_episodes must be at least 1", a.config.display());
    }
    for name in cfg.net_by_method.keys() {
        let Some(&method) = cfg.methods.iter().find(|m| m.name() == name) else {
            bail!(
                "{}: [net_by_method.{name}] names no method of `methods`",
                a.config.display()
            );
        };
        net_of(&cfg, method)
            .with_context(|| format!("{}: [net_by_method.{name}]", a.config.display()))?;
    }
    Ok(cfg)
}

/// Recursively sets `set`'s keys in `base` (tables merge, anything else replaces).
pub(crate) fn merge_toml(base: &mut toml::Table, set: &toml::Table) {
    for (k, v) in set {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(s)) => merge_toml(b, s),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// `[net]` with `method`'s `[net_by_method]` keys set.
fn net_of(cfg: &ExperimentConfig, method: Method) -> Result<NetConfig> {
    let Some(set) = cfg.net_by_method.get(method.name()) else {
        return Ok(cfg.net.clone());
    };
    let mut net = toml::Table::try_from(&cfg.net)?;
    merge_toml(&mut net, set);
    Ok(net.try_into()?)
}

/// The training configuration of one (method, seed).
fn run_config(cfg: &ExperimentConfig, method: Method, seed: u64) -> Result<TrainConfig> {
    Ok(TrainConfig {
        method,
        steps: cfg.steps,
        seed,
        tasks: cfg.tasks.clone(),
        snapshots: cfg.snapshots,
        pool: cfg.pool.clone(),
        net: net_of(cfg, method)?,
        ppo: cfg.ppo.clone(),
        distill: cfg.distill.clone(),
        init: cfg.init.clone(),
    })
}

/// Progress of an experiment, kept in `DIR/progress.json`: wall time spent per run.
#[derive(Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct Progress {
    /// Seconds of training per run directory name, summed over invocations.
    pub(crate) wall_s: std::collections::BTreeMap<String, f64>,
}

impl Progress {
    /// `DIR/progress.json`, or none yet.
    pub(crate) fn load(out: &Path) -> Progress {
        std::fs::read(out.join("progress.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default()
    }

    /// Seconds of training recorded, over all runs.
    pub(crate) fn total_s(&self) -> f64 {
        self.wall_s.values().sum()
    }
}

/// Trains (or continues, or reuses) every (method, seed); returns the run directories.
fn train_all(
    a: &ExperimentArgs,
    cfg: &ExperimentConfig,
    methods: &[Method],
) -> Result<Vec<(Method, u64, PathBuf)>> {
    let runs = a.out.join("runs");
    std::fs::create_dir_all(&runs).with_context(|| format!("creating {}", runs.display()))?;
    write_atomic(
        &a.out.join("experiment.toml"),
        toml::to_string(cfg)?.as_bytes(),
    )?;
    let mut progress = Progress::load(&a.out);
    let total = methods.len() * cfg.seeds.len();
    let mut out = Vec::new();
    for (k, &method) in methods.iter().enumerate() {
        for (s, &seed) in cfg.seeds.iter().enumerate() {
            let name = format!("{}-s{seed}", method_name(method));
            let tc = run_config(cfg, method, seed)?;
            let index = k * cfg.seeds.len() + s + 1;
            let reuse = reusable_run(a, &name, &tc);
            let dir = train_run(a, &name, tc, reuse, (index, total), &mut progress)?;
            if !finished(&dir) {
                bail!("{name} stopped before its last iteration (--stop-after-iterations); run the same command again to continue");
            }
            out.push((method, seed, dir));
        }
    }
    Ok(out)
}

/// The finished run of `--runs-from` with configuration `tc`: in the first directory that
/// has one, its run `name` if that is one, else the first (by name) of its `runs/` that is
/// — an ablation variant's run, say, reused as a method's run of the same settings.
pub(crate) fn reusable_run(a: &ExperimentArgs, name: &str, tc: &TrainConfig) -> Option<PathBuf> {
    let fits = |d: &PathBuf| same_run(d, tc) && complete(d, tc);
    a.runs_from.iter().find_map(|from| {
        let runs = from.join("runs");
        let named = runs.join(name);
        if fits(&named) {
            return Some(named);
        }
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(&runs)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|d| d.is_dir())
            .collect();
        dirs.sort();
        dirs.into_iter().find(fits)
    })
}

/// Trains (or continues, or reuses the finished run in `reuse` when it holds the same
/// configuration) the run `name` of configuration `tc` under `DIR/runs/`, the `index`-th
/// of `total`; adds its wall time to `progress` (saved). Returns its directory.
pub(crate) fn train_run(
    a: &ExperimentArgs,
    name: &str,
    tc: TrainConfig,
    reuse: Option<PathBuf>,
    (index, total): (usize, usize),
    progress: &mut Progress,
) -> Result<PathBuf> {
    let reused = reuse.filter(|d| same_run(d, &tc) && complete(d, &tc));
    let dir = reused.unwrap_or_else(|| a.out.join("runs").join(name));
    // The mean of every run recorded so far (this invocation's and, with `--only`, other
    // invocations' into the same directory) times the runs this invocation has left.
    let recorded = progress.wall_s.len();
    // A blob of the last iteration is a finished run, with or without its checkpoint.
    let done = complete(&dir, &tc);
    // A run finished without the snapshots asked for trains again from the start: the same
    // run bit for bit (snapshots leave the training alone), now keeping them.
    let again = !done && finished(&dir);
    if again {
        eprintln!("{name}: finished without snapshots; training it again to keep them");
    }
    let resume = !done && !again && dir.join("checkpoint.json").exists();
    let eta = if recorded > 0 && !done {
        let per_run = progress.total_s() / recorded as f64;
        format!(
            ", about {:.0} min left",
            per_run * (total - index + 1) as f64 / 60.0
        )
    } else {
        String::new()
    };
    eprintln!("[{index}/{total}] {name}: {}{eta}", dir.display());
    if let Some(existing) = read_run_config(&dir)? {
        if !same_config(&existing, &tc) {
            bail!(
                "{} holds a run with another configuration; use another --out (nothing was changed)",
                dir.display()
            );
        }
    }
    if done {
        eprintln!("{name}: finished (at its last iteration), not trained again");
        strider::plot::keep_compressed_metrics(&dir)?;
        return Ok(dir);
    }
    let t = std::time::Instant::now();
    train(tc, &dir, resume, a.stop_after_iterations, a.quiet)?;
    strider::plot::keep_compressed_metrics(&dir)?;
    // Another invocation may have recorded its runs meanwhile (`--only` on other cores).
    let spent = progress.wall_s.get(name).copied().unwrap_or(0.0);
    *progress = Progress::load(&a.out);
    progress
        .wall_s
        .insert(name.to_owned(), spent + t.elapsed().as_secs_f64());
    write_atomic(
        &a.out.join("progress.json"),
        &serde_json::to_vec_pretty(progress)?,
    )?;
    Ok(dir)
}

/// The file-name part of an evaluation cache for the task selector `split`: the selector
/// itself with no colon (`train`, `hopper-00_ice`), or for a list too long for a file name
/// (a 60-task pool), `tasks-` and the list's CRC-32.
fn cache_name(split: &str) -> String {
    const LONGEST: usize = 96;
    if split.len() <= LONGEST {
        split.replace(':', "_")
    } else {
        format!(
            "tasks-{:08x}",
            strider_runtime::blob::crc32(split.as_bytes())
        )
    }
}

/// Whether the run in `dir` finished with what `tc` asks to keep: with `snapshots`, its
/// last iteration's snapshot among them.
pub(crate) fn complete(dir: &Path, tc: &TrainConfig) -> bool {
    finished(dir) && (tc.snapshots == 0 || last_snapshot(dir).is_some())
}

/// The snapshot of a run's last iteration, if it kept one.
fn last_snapshot(dir: &Path) -> Option<PathBuf> {
    let cfg = read_run_config(dir).ok()??;
    let path = strider::select::snapshot_path(dir, cfg.iterations());
    path.exists().then_some(path)
}

/// Whether the run in `dir` finished: its `policy.blob` is the one its configuration's last
/// iteration writes (the blob's note names the iteration).
pub(crate) fn finished(dir: &Path) -> bool {
    let (Ok(Some(cfg)), Ok(bytes)) = (read_run_config(dir), std::fs::read(dir.join("policy.blob")))
    else {
        return false;
    };
    let Ok(policy) = strider_runtime::blob::Policy::from_bytes(&bytes) else {
        return false;
    };
    policy.manifest.note == strider::train::run_note(&cfg, cfg.iterations())
}

fn read_run_config(dir: &Path) -> Result<Option<TrainConfig>> {
    let p = dir.join("config.toml");
    if p.exists() {
        TrainConfig::load(&p).map(Some)
    } else {
        Ok(None)
    }
}

/// Whether a run's stored config is `tc`: the same effective configuration
/// ([`TrainConfig::effective`]) up to the world count `train` may raise to one world per
/// task, which it writes back.
fn same_config(stored: &TrainConfig, tc: &TrainConfig) -> bool {
    let mut a = stored.effective();
    let mut b = tc.effective();
    a.ppo.num_envs = 0;
    a.ppo.num_steps = 0;
    b.ppo.num_envs = 0;
    b.ppo.num_steps = 0;
    a == b
}

pub(crate) fn same_run(dir: &Path, tc: &TrainConfig) -> bool {
    matches!(read_run_config(dir), Ok(Some(c)) if same_config(&c, tc))
        && dir.join("policy.blob").exists()
}

/// Evaluates a run's blob (its final one, or with `export = "selected"` its selected
/// snapshot) on `split`, cached in the run directory (the cache holds while the blob, the
/// episodes and the simulator's [`strider_sim::PHYSICS_REVISION`] do).
pub(crate) fn eval_run(
    dir: &Path,
    split: &str,
    cfg: &ExperimentConfig,
    pool: &strider_sim::family::Pool,
) -> Result<Vec<TaskEval>> {
    let (blob_name, prefix) = match cfg.export {
        Export::Final => ("policy.blob", "eval"),
        Export::Selected => {
            ensure_selected(dir, cfg)?;
            ("selected.blob", "eval-selected")
        }
    };
    let blob_path = dir.join(blob_name);
    let bytes = strider::files::read_blob(&blob_path)?;
    let crc = bytes
        .get(bytes.len().saturating_sub(4)..)
        .unwrap_or(&[])
        .to_vec();
    let cache = dir.join(format!("{prefix}-{}.json", cache_name(split)));
    let key = json!({
        "episodes": cfg.eval_episodes,
        "seed": EVAL_SEED,
        "blob_crc": crc,
        "physics": strider_sim::PHYSICS_REVISION,
    });
    if let Ok(b) = std::fs::read(&cache) {
        if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&b) {
            if v["key"] == key {
                if let Ok(r) = serde_json::from_value(v["tasks"].clone()) {
                    return Ok(r);
                }
            }
        }
    }
    let policy = strider::files::policy_of(&blob_path, &bytes)?;
    let tasks = resolve_tasks(pool, &[split.to_string()])?;
    let r = evaluate(&policy, &tasks, cfg.eval_episodes, EVAL_SEED)?;
    write_atomic(
        &cache,
        &serde_json::to_vec_pretty(&json!({"key": key, "tasks": r}))?,
    )?;
    Ok(r)
}

/// Selects the run's best snapshot on its own tasks ([`strider::select::select`], scored
/// against `cfg.specialists`) unless `selection.json` already covers its snapshots.
fn ensure_selected(dir: &Path, cfg: &ExperimentConfig) -> Result<()> {
    use strider::select::{current, select, DEFAULT_EPISODES};
    if current(dir, DEFAULT_EPISODES)?.is_some() {
        return Ok(());
    }
    let tc = read_run_config(dir)?.with_context(|| format!("{}: no config.toml", dir.display()))?;
    let tasks = strider::train::setup(&tc)?.tasks;
    // Scored against the specialists when they cover every task the run trains on, else by
    // the mean return (as a run without teachers selects at its end).
    let specialists = (!cfg.specialists.is_empty())
        .then(|| Specialists::load(&cfg.specialists))
        .transpose()?
        .filter(|s| tasks.iter().all(|t| s.get(&t.name).is_some()));
    eprintln!("{}: selecting among its snapshots", dir.display());
    select(dir, &tasks, specialists.as_ref(), DEFAULT_EPISODES, true)?;
    Ok(())
}

/// Mean and sample standard deviation.
pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let s = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (m, s)
}

/// The paper's statistics of per-task returns: mean of the 5 lowest, of the 5 highest, and
/// their ratio (fewer than 10 tasks: the lower and upper halves).
pub fn bottom_top(returns: &[f64]) -> (f64, f64, f64) {
    let mut r = returns.to_vec();
    r.sort_by(f64::total_cmp);
    let k = 5.min(r.len() / 2).max(1).min(r.len());
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    let bottom = mean(&r[..k]);
    let top = mean(&r[r.len() - k..]);
    (bottom, top, bottom / top)
}

/// Per task, its mean return.
fn task_returns(ev: &[TaskEval]) -> TaskReturns {
    ev.iter().map(|e| (e.task.clone(), e.mean_return)).collect()
}

/// Adds the keys of `extra` (an object) to `row` (an object).
fn merge_json(row: &mut serde_json::Value, extra: serde_json::Value) {
    if let (Some(r), serde_json::Value::Object(e)) = (row.as_object_mut(), extra) {
        r.extend(e);
    }
}

/// The configuration's specialists, loaded once for every split they score; `None` when it
/// names none.
fn specialists_of(cfg: &ExperimentConfig) -> Result<Option<Specialists>> {
    if cfg.specialists.is_empty() {
        return Ok(None);
    }
    Specialists::load(&cfg.specialists).map(Some)
}

/// Each method's per-seed evaluations `[(method, [seed] → [(task, return)])]` scored
/// against `specialists`.
fn scores_of(
    specialists: &Specialists,
    evaluated: &[(String, Vec<TaskReturns>)],
) -> Result<Vec<Scores>> {
    evaluated
        .iter()
        .map(|(_, r)| Scores::new(r, specialists))
        .collect()
}

/// The specialist-normalised score of each method (`scores`, in the order of
/// `evaluated`), every pair of methods compared: the Markdown tables and, per method, the
/// JSON keys.
fn sns_section(
    evaluated: &[(String, Vec<TaskReturns>)],
    scores: &[Scores],
) -> Result<(String, Vec<serde_json::Value>)> {
    let mut md = String::from(
        "\nSpecialist-normalised score (s = return / the task's specialist's return; \
         `docs/results.md` defines each column):\n\n\
         | method | sns_mean | sns_iqm [95 % CI] | sns_worst (task) | sns_coverage_80 |\n|---|---|---|---|---|\n",
    );
    for ((name, _), s) in evaluated.iter().zip(scores) {
        md.push_str(&format!("| {name} | {} |\n", sns_cells(&s.summary())));
    }
    md.push_str(&per_ground_table(evaluated, scores));
    md.push_str(
        "\nPaired difference of min(s, 1.2), row − column, over (task, seed) [95 % CI]:\n\n|  |",
    );
    for (name, _) in evaluated {
        md.push_str(&format!(" {name} |"));
    }
    md.push_str(&format!("\n|---|{}\n", "---|".repeat(evaluated.len())));
    let mut rows = Vec::new();
    for ((name, _), s) in evaluated.iter().zip(scores) {
        md.push_str(&format!("| {name} |"));
        let mut vs = serde_json::Map::new();
        for ((other, _), o) in evaluated.iter().zip(scores) {
            if other == name {
                md.push_str(" — |");
                continue;
            }
            let p = paired(s, o)?;
            md.push_str(&format!(
                " {:+.3} [{:+.3}, {:+.3}] |",
                p.mean_diff, p.ci95[0], p.ci95[1]
            ));
            vs.insert(
                other.clone(),
                json!({"mean_diff": p.mean_diff, "ci95": p.ci95}),
            );
        }
        md.push('\n');
        let mut row = sns_json(s);
        row["paired_sns"] = serde_json::Value::Object(vs);
        rows.push(row);
    }
    Ok((md, rows))
}

/// Per ground (in the order the tasks first name them), each method's `sns_mean` and
/// worst task.
fn per_ground_table(evaluated: &[(String, Vec<TaskReturns>)], scores: &[Scores]) -> String {
    let mut grounds: Vec<&str> = Vec::new();
    for t in scores.first().map_or(&[][..], |s| &s.tasks[..]) {
        if !grounds.contains(&ground_of(t)) {
            grounds.push(ground_of(t));
        }
    }
    let mut md = format!(
        "\nPer ground, sns_mean (sns_worst):\n\n| method |{}\n|---|{}\n",
        grounds
            .iter()
            .map(|g| format!(" {g} |"))
            .collect::<String>(),
        "---|".repeat(grounds.len())
    );
    for ((name, _), s) in evaluated.iter().zip(scores) {
        md.push_str(&format!("| {name} |"));
        for &g in &grounds {
            let sum = s.subset(|t| ground_of(t) == g).summary();
            md.push_str(&format!(
                " {} ({:.3}) |",
                pm(sum.sns_mean.mean, sum.sns_mean.std, 3),
                sum.sns_worst
            ));
        }
        md.push('\n');
    }
    md
}

/// The specialist-normalised summary of `s` as JSON: over all its tasks, and per ground.
pub(crate) fn sns_json(s: &Scores) -> serde_json::Value {
    let mut grounds: Vec<&str> = s.tasks.iter().map(|t| ground_of(t)).collect();
    grounds.sort_unstable();
    grounds.dedup();
    let per_ground: serde_json::Map<String, serde_json::Value> = grounds
        .iter()
        .map(|&g| {
            let sub = s.subset(|t| ground_of(t) == g).summary();
            (g.to_owned(), json!(sub))
        })
        .collect();
    let mut v = json!(s.summary());
    v["per_ground"] = serde_json::Value::Object(per_ground);
    v["per_task"] = json!(s
        .tasks
        .iter()
        .zip(s.task_means())
        .map(|(t, m)| json!({"task": t, "s": m}))
        .collect::<Vec<_>>());
    v
}

/// The table cells `sns_mean | sns_iqm [CI] | sns_worst | sns_coverage_80`.
pub(crate) fn sns_cells(sum: &Summary) -> String {
    format!(
        "{} | {:.3} [{:.3}, {:.3}] | {:.3} ({}) | {:.2}",
        pm(sum.sns_mean.mean, sum.sns_mean.std, 3),
        sum.sns_iqm,
        sum.sns_ci95[0],
        sum.sns_ci95[1],
        sum.sns_worst,
        sum.worst_task,
        sum.sns_coverage_80
    )
}

pub(crate) fn pm(m: f64, s: f64, digits: usize) -> String {
    format!("{m:.digits$} ± {s:.digits$}")
}

fn multitask(a: ExperimentArgs) -> Result<()> {
    let cfg = load(&a)?;
    let pool = load_pool(cfg.pool.as_deref())?;
    let started = std::time::Instant::now();
    let runs = train_all(&a, &cfg, &cfg.methods)?;
    let split = cfg.tasks.join(",");
    let mut rows = Vec::new();
    let mut evaluated = Vec::new();
    let mut md = String::from(
        "| method | Avg.Bottom5 | Avg.Top5 | Ratio.Avg | mean return |\n|---|---|---|---|---|\n",
    );
    for &method in &cfg.methods {
        let mut b5 = Vec::new();
        let mut t5 = Vec::new();
        let mut ratio = Vec::new();
        let mut mean = Vec::new();
        let mut per_seed = Vec::new();
        let mut returns = Vec::new();
        for (_, seed, dir) in runs.iter().filter(|r| r.0 == method) {
            let ev = eval_run(dir, &split, &cfg, &pool)?;
            returns.push(task_returns(&ev));
            let rets: Vec<f64> = ev.iter().map(|e| e.mean_return).collect();
            let (b, t, r) = bottom_top(&rets);
            b5.push(b);
            t5.push(t);
            ratio.push(r);
            mean.push(rets.iter().sum::<f64>() / rets.len().max(1) as f64);
            per_seed.push(
                json!({"seed": seed, "avg_bottom5": b, "avg_top5": t, "ratio_avg": r, "tasks": ev}),
            );
        }
        let (bm, bs) = mean_std(&b5);
        let (tm, ts) = mean_std(&t5);
        let (rm, rs) = mean_std(&ratio);
        let (mm, ms) = mean_std(&mean);
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            method_name(method),
            pm(bm, bs, 1),
            pm(tm, ts, 1),
            pm(rm, rs, 3),
            pm(mm, ms, 1)
        ));
        rows.push(json!({
            "method": method_name(method),
            "avg_bottom5": {"mean": bm, "std": bs},
            "avg_top5": {"mean": tm, "std": ts},
            "ratio_avg": {"mean": rm, "std": rs},
            "mean_return": {"mean": mm, "std": ms},
            "seeds": per_seed,
        }));
        evaluated.push((method_name(method), returns));
    }
    if let Some(specialists) = specialists_of(&cfg)? {
        let scores = scores_of(&specialists, &evaluated)?;
        let (sns_md, sns_rows) = sns_section(&evaluated, &scores)?;
        md.push_str(&sns_md);
        for (row, extra) in rows.iter_mut().zip(sns_rows) {
            merge_json(row, extra);
        }
    }
    let meta = json!({
        "experiment": "multitask",
        "steps_per_method_and_seed": cfg.steps,
        "seeds": cfg.seeds,
        "tasks": split,
        "eval_episodes": cfg.eval_episodes,
        "eval_seed": EVAL_SEED,
        "export": cfg.export,
        "quick": a.quick,
    });
    let table = json!({"meta": meta, "methods": rows});
    write_atomic(
        &a.out.join("table1.json"),
        &serde_json::to_vec_pretty(&table)?,
    )?;
    let header = format!(
        "Table I — multi-task training on `{split}`: {} env steps per method and seed, seeds {:?}; \
         per-task returns of {}, {} deterministic episode(s) each; mean ± std over seeds.\n\n",
        cfg.steps,
        cfg.seeds,
        cfg.export.describe(),
        cfg.eval_episodes
    );
    write_atomic(&a.out.join("table1.md"), (header.clone() + &md).as_bytes())?;
    curves(&a.out, &cfg, &runs)?;
    println!("{header}{md}");
    eprintln!(
        "wrote {}/table1.md, table1.json ({:.0} s this invocation)",
        a.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The curve of `column` (`mean` or a task) over the seeds' runs, against iteration: the
/// mean over seeds, and the band from the lowest to the highest seed, each a moving
/// average over `SMOOTH` iterations.
fn seed_curve(label: String, runs: &[&PathBuf], column: &str) -> Result<Line> {
    let mut per: Vec<Vec<f64>> = Vec::new();
    for dir in runs {
        let c = strider::plot::read_run_metrics(dir)?;
        let v = if column == "mean" {
            c.mean
        } else {
            c.tasks
                .into_iter()
                .find(|t| t.0 == column)
                .map(|t| t.1)
                .unwrap_or_default()
        };
        per.push(smooth(&v, SMOOTH));
    }
    let n = per.iter().map(Vec::len).min().unwrap_or(0);
    let mut points = Vec::new();
    let mut band = Vec::new();
    for i in 0..n {
        let vals: Vec<f64> = per.iter().map(|v| v[i]).filter(|x| x.is_finite()).collect();
        if vals.is_empty() {
            continue;
        }
        let x = (i + 1) as f64;
        points.push((x, vals.iter().sum::<f64>() / vals.len() as f64));
        if per.len() > 1 {
            let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            band.push((x, lo, hi));
        }
    }
    Ok(Line {
        label,
        points,
        band,
    })
}

/// Iterations averaged in the figures.
const SMOOTH: usize = 25;

/// Fig. 4 (mean return per method against iteration) and Fig. 5 (one panel per task).
fn curves(out: &Path, cfg: &ExperimentConfig, runs: &[(Method, u64, PathBuf)]) -> Result<()> {
    if let Some(r) = runs.iter().find(|r| !strider::plot::has_run_metrics(&r.2)) {
        eprintln!(
            "{} has no metrics.csv or {}: fig4.png and fig5.png are left as they are",
            r.2.display(),
            strider::plot::METRICS_GZ
        );
        return Ok(());
    }
    let by_method =
        |m: Method| -> Vec<&PathBuf> { runs.iter().filter(|r| r.0 == m).map(|r| &r.2).collect() };
    let mut lines = Vec::new();
    for &m in &cfg.methods {
        lines.push(seed_curve(method_name(m), &by_method(m), "mean")?);
    }
    strider::plot::write_panels(
        &out.join("fig4.png"),
        &format!(
            "Mean return over the training tasks: mean of {} seeds and their range ({SMOOTH}-iteration average)",
            cfg.seeds.len()
        ),
        "iteration",
        "episode return",
        &[("all tasks".into(), lines)],
        1,
        (960, 560),
    )?;
    let tasks: Vec<String> = match runs.first() {
        Some(r) => strider::plot::read_run_metrics(&r.2)?
            .tasks
            .into_iter()
            .map(|t| t.0)
            .collect(),
        None => Vec::new(),
    };
    let mut panels = Vec::new();
    for t in &tasks {
        let mut lines = Vec::new();
        for &m in &cfg.methods {
            lines.push(seed_curve(method_name(m), &by_method(m), t)?);
        }
        panels.push((t.clone(), lines));
    }
    strider::plot::write_panels(
        &out.join("fig5.png"),
        "Return per training task: mean over seeds and their range (moving average)",
        "iteration",
        "return",
        &panels,
        5,
        (300, 220),
    )
}

fn transfer(a: ExperimentArgs) -> Result<()> {
    let cfg = load(&a)?;
    let pool = load_pool(cfg.pool.as_deref())?;
    let runs = train_all(&a, &cfg, &cfg.methods)?;
    let seen = cfg.tasks.join(",");
    let mut rows = Vec::new();
    let mut evaluated: [Vec<_>; 2] = [Vec::new(), Vec::new()];
    let mut md = String::from(
        "| method | seen return | seen length | unseen return | unseen length |\n|---|---|---|---|---|\n",
    );
    for &method in &cfg.methods {
        let mut cells = Vec::new();
        let mut js = serde_json::Map::new();
        for split in [seen.as_str(), "unseen"] {
            let mut rets = Vec::new();
            let mut lens = Vec::new();
            let mut per_seed = Vec::new();
            let mut returns = Vec::new();
            for (_, seed, dir) in runs.iter().filter(|r| r.0 == method) {
                let ev = eval_run(dir, split, &cfg, &pool)?;
                returns.push(task_returns(&ev));
                let n = ev.len().max(1) as f64;
                let r = ev.iter().map(|e| e.mean_return).sum::<f64>() / n;
                let l = ev.iter().map(|e| e.mean_length).sum::<f64>() / n;
                rets.push(r);
                lens.push(l);
                per_seed
                    .push(json!({"seed": seed, "mean_return": r, "mean_length": l, "tasks": ev}));
            }
            let (rm, rs) = mean_std(&rets);
            let (lm, ls) = mean_std(&lens);
            cells.push(pm(rm, rs, 1));
            cells.push(pm(lm, ls, 1));
            let key = if split == "unseen" { "unseen" } else { "seen" };
            evaluated[usize::from(key == "unseen")].push((method_name(method), returns));
            js.insert(
                key.into(),
                json!({"tasks": split, "mean_return": {"mean": rm, "std": rs}, "mean_length": {"mean": lm, "std": ls}, "seeds": per_seed}),
            );
        }
        md.push_str(&format!(
            "| {} | {} |\n",
            method_name(method),
            cells.join(" | ")
        ));
        js.insert("method".into(), json!(method_name(method)));
        rows.push(serde_json::Value::Object(js));
    }
    if let Some(specialists) = specialists_of(&cfg)? {
        let scores = [
            scores_of(&specialists, &evaluated[0])?,
            scores_of(&specialists, &evaluated[1])?,
        ];
        for (k, key) in ["seen", "unseen"].into_iter().enumerate() {
            let (sns_md, sns_rows) = sns_section(&evaluated[k], &scores[k])?;
            md.push_str(&format!("\n### {key} tasks\n{sns_md}"));
            for (row, extra) in rows.iter_mut().zip(sns_rows) {
                merge_json(&mut row[key], extra);
            }
        }
        md.push_str(&transfer_routes(&evaluated, &scores, &mut rows));
    }
    let meta = json!({
        "experiment": "transfer",
        "trained_on": seen,
        "steps_per_method_and_seed": cfg.steps,
        "seeds": cfg.seeds,
        "eval_episodes": cfg.eval_episodes,
        "eval_seed": EVAL_SEED,
        "quick": a.quick,
    });
    write_atomic(
        &a.out.join("table2.json"),
        &serde_json::to_vec_pretty(&json!({"meta": meta, "methods": rows}))?,
    )?;
    let header = format!(
        "Table II — zero-shot transfer: trained on `{seen}` ({} env steps per method and seed, seeds {:?}), \
         evaluated on the seen and the unseen robot × ground combinations with the exported blobs, {} deterministic \
         episode(s) per task; mean ± std over seeds of the mean over tasks.\n\n",
        cfg.steps, cfg.seeds, cfg.eval_episodes
    );
    write_atomic(&a.out.join("table2.md"), (header.clone() + &md).as_bytes())?;
    println!("{header}{md}");
    Ok(())
}

/// Zero-shot by route: the unseen tasks grouped by their robot's training ground(s) and the
/// unseen ground (`ice → grass`, `ice+snow+concrete → grass`), each method's sns_mean and
/// worst task per route, and its unseen sns_mean over its seen one; added to `rows` as
/// `unseen.per_route` and `unseen.sns_ratio_to_seen`. `scores` are the seen and the unseen
/// evaluations' scores.
fn transfer_routes(
    evaluated: &[Vec<(String, Vec<TaskReturns>)>; 2],
    [seen, unseen]: &[Vec<Scores>; 2],
    rows: &mut [serde_json::Value],
) -> String {
    let robot_of = |t: &str| t.split_once(':').map_or(t, |(r, _)| r).to_owned();
    let mut trained: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for t in seen.first().map_or(&[][..], |s| &s.tasks[..]) {
        let grounds = trained.entry(robot_of(t)).or_default();
        if !grounds.iter().any(|g| g == ground_of(t)) {
            grounds.push(ground_of(t).to_owned());
        }
    }
    let route = |t: &str| {
        let from = trained
            .get(&robot_of(t))
            .map_or("—".into(), |g| g.join("+"));
        format!("{from} → {}", ground_of(t))
    };
    let mut routes: Vec<String> = Vec::new();
    for t in unseen.first().map_or(&[][..], |s| &s.tasks[..]) {
        if !routes.contains(&route(t)) {
            routes.push(route(t));
        }
    }
    let mut md = format!(
        "\n### unseen tasks by route\n\nPer robot's training ground(s) → unseen ground, sns_mean \
         (sns_worst); and the unseen sns_mean over the seen one:\n\n| method |{} unseen / seen |\n|---|{}---|\n",
        routes.iter().map(|r| format!(" {r} |")).collect::<String>(),
        "---|".repeat(routes.len())
    );
    for (k, ((name, _), u)) in evaluated[1].iter().zip(unseen).enumerate() {
        md.push_str(&format!("| {name} |"));
        let mut per_route = serde_json::Map::new();
        for r in &routes {
            let sum = u.subset(|t| route(t) == *r).summary();
            md.push_str(&format!(
                " {} ({:.3}) |",
                pm(sum.sns_mean.mean, sum.sns_mean.std, 3),
                sum.sns_worst
            ));
            per_route.insert(
                r.clone(),
                json!({"sns_mean": sum.sns_mean, "sns_worst": sum.sns_worst}),
            );
        }
        let ratio = u.summary().sns_mean.mean / seen[k].summary().sns_mean.mean;
        md.push_str(&format!(" {ratio:.2} |\n"));
        if let Some(row) = rows.get_mut(k) {
            merge_json(
                &mut row["unseen"],
                json!({"per_route": per_route, "sns_ratio_to_seen": ratio}),
            );
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_task_list_names_its_cache_by_its_checksum() {
        assert_eq!(cache_name("train"), "train");
        assert_eq!(cache_name("hopper-00:ice"), "hopper-00_ice");
        let long: Vec<String> = (0..60).map(|i| format!("hopper-{i:02}:ice")).collect();
        let name = cache_name(&long.join(","));
        assert!(name.starts_with("tasks-") && name.len() == 14, "{name}");
        assert_ne!(name, cache_name(&long[1..].join(",")));
    }

    #[test]
    fn bottom_top_follows_the_paper() {
        let r: Vec<f64> = (1..=20).map(|i| i as f64 * 100.0).collect();
        let (b, t, ratio) = bottom_top(&r);
        assert_eq!(b, 300.0); // mean of 100…500
        assert_eq!(t, 1800.0); // mean of 1600…2000
        assert!((ratio - 300.0 / 1800.0).abs() < 1e-12);
        let (b, t, _) = bottom_top(&[5.0, 1.0, 3.0, 7.0]);
        assert_eq!((b, t), (2.0, 6.0));
    }

    #[test]
    fn shipped_configs_parse() {
        for f in ["paper-multitask.toml", "paper-transfer.toml"] {
            let p = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../configs")
                .join(f);
            let text = std::fs::read_to_string(&p).expect("config");
            let c: ExperimentConfig = toml::from_str(&text).expect("parses");
            assert!(c.seeds.len() >= 3 && !c.methods.is_empty(), "{f}");
        }
    }
}
