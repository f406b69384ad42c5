//! Training a method over a set of tasks into a run directory: the configuration
//! ([`TrainConfig`], `configs/*.toml`), its resolution into tasks and a model ([`setup`]),
//! the worlds, and the training loop ([`train`]) with its metrics, checkpoints
//! ([`crate::checkpoint`]) and exported `policy.blob`.

use crate::checkpoint;
use crate::distill::{self, DistillConfig};
use crate::files::write_atomic;
use crate::init::InitConfig;
use crate::model::{Model, ObsNorm, Spec};
use crate::ppo::{Metrics, Ppo, PpoConfig, SharedPpo, Teachers, WorldTask, ANY_ROW};
use crate::tasks::{load_pool, resolve_tasks};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use std::io::Write;
use std::path::{Path, PathBuf};
use strider_runtime::blob::ModelKind;
use strider_sim::batch::Batch;

/// Methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The paper's GNN-embedding.
    GnnEmbedding,
    /// Plain PPO: one MLP for every task, no task information.
    Mlp,
    /// HCP-I: MLP + robot embedding.
    HcpI,
    /// The paper's "w/o GNN": MLP + robot and ground embeddings.
    MlpEmbedding,
}

impl Method {
    /// The method's name on the command line and in files (`gnn-embedding`, `mlp`, `hcp-i`,
    /// `mlp-embedding`).
    pub fn name(self) -> &'static str {
        match self {
            Method::GnnEmbedding => "gnn-embedding",
            Method::Mlp => "mlp",
            Method::HcpI => "hcp-i",
            Method::MlpEmbedding => "mlp-embedding",
        }
    }

    /// The method whose network a blob of `kind` holds.
    pub fn of_kind(kind: ModelKind) -> Method {
        match kind {
            ModelKind::GnnEmbedding => Method::GnnEmbedding,
            ModelKind::Mlp => Method::Mlp,
            ModelKind::MlpRobotEmbedding => Method::HcpI,
            ModelKind::MlpEmbedding => Method::MlpEmbedding,
        }
    }

    fn kind(self) -> ModelKind {
        match self {
            Method::GnnEmbedding => ModelKind::GnnEmbedding,
            Method::Mlp => ModelKind::Mlp,
            Method::HcpI => ModelKind::MlpRobotEmbedding,
            Method::MlpEmbedding => ModelKind::MlpEmbedding,
        }
    }
}

/// Network sizes. The defaults are the multitask recipe's compact GNN (H 32, T 2, a 128 × 128
/// head, embeddings 16 + 16); [`NetConfig::paper`] is the paper's size.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// GNN width.
    pub hidden: usize,
    /// GNN rounds.
    pub rounds: usize,
    /// Hidden layers of the GNN head.
    pub head: Vec<usize>,
    /// Hidden layers of the MLP baselines (CleanRL: 64 × 64).
    pub mlp: Vec<usize>,
    /// Robot embedding width.
    pub robot_embed: usize,
    /// Ground embedding width.
    pub env_embed: usize,
    /// Dense tanh layers of each GNN round's feature update (eq. 3): 1 is GraphSAGE's
    /// single layer, more the paper's FeatureUpdate MLP (each `hidden` wide; blob format
    /// version 2).
    pub update_layers: usize,
    /// Width of a learnt embedding row per graph node (each joint of each skeleton has its
    /// own), read beside the node's observation slots; 0: none (blob format version 4
    /// when set).
    #[serde(skip_serializing_if = "is_zero")]
    pub node_embed: usize,
    /// Hidden layers of a separate MLP critic on the flat observation and the embeddings
    /// (e.g. `[256, 256]`; it is trained, never exported); empty: the critic is the
    /// policy's architecture.
    pub critic: Vec<usize>,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            hidden: 32,
            rounds: 2,
            head: vec![128, 128],
            mlp: vec![64, 64],
            robot_embed: 16,
            env_embed: 16,
            update_layers: 1,
            node_embed: 0,
            critic: Vec::new(),
        }
    }
}

impl NetConfig {
    /// The paper's network: H 64, T 3, a 64-wide head, embeddings 16 + 16.
    pub fn paper() -> Self {
        NetConfig {
            hidden: 64,
            rounds: 3,
            head: vec![64],
            ..NetConfig::default()
        }
    }
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// Snapshots the recipe keeps ([`TrainConfig::recipe`]): the best of them on the run's tasks
/// scored above the last iteration's blob on the 20-task pool (docs/results.md, "Recipe
/// ablations").
pub const RECIPE_SNAPSHOTS: usize = 8;

/// The MLP methods' hidden layers in the recipe ([`TrainConfig::recipe`]): at 128 × 128 the
/// distilled MLP baselines scored above their 64 × 64 runs (docs/results.md, Table I on the
/// default recipe). [`NetConfig::default`] keeps CleanRL's 64 × 64, which the paper
/// protocol's configurations are written against.
pub const RECIPE_MLP: [usize; 2] = [128, 128];

/// A training run's configuration file (`configs/*.toml`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Method.
    pub method: Method,
    /// Env-step budget.
    pub steps: u64,
    /// Seed.
    pub seed: u64,
    /// Tasks: `train`, `unseen`, or a list of `ROBOT:GROUND`.
    pub tasks: Vec<String>,
    /// Policy snapshots to keep for `strider select`: about this many blobs over the last
    /// quarter of the run and the final one, in `OUT/snapshots/` (0: none). They leave the
    /// training unchanged.
    #[serde(skip_serializing_if = "is_zero")]
    pub snapshots: usize,
    /// Pool file (default: the shipped pool).
    pub pool: Option<PathBuf>,
    /// Network sizes.
    pub net: NetConfig,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// Distillation from per-task teachers while PPO trains (off by default).
    pub distill: DistillConfig,
    /// Where the run starts: a fresh network, or an exported policy's ([`crate::init`]).
    pub init: InitConfig,
}

impl TrainConfig {
    /// The configuration with every setting that cannot act on the trained policy reset to
    /// its default: the snapshots kept, the `[distill]` weights without teachers, the GNN's sizes for an MLP method
    /// and the MLP's layers for the GNN. Two configurations train the same policy when their
    /// effective configurations are equal, whatever defaults each was written with.
    pub fn effective(&self) -> TrainConfig {
        let mut c = self.clone();
        c.snapshots = 0;
        if c.distill.teachers.is_none() {
            c.distill = DistillConfig::default();
        }
        let net = NetConfig::default();
        if c.method == Method::GnnEmbedding {
            c.net.mlp = net.mlp;
        } else {
            (c.net.hidden, c.net.rounds, c.net.head) = (net.hidden, net.rounds, net.head);
            c.net.update_layers = net.update_layers;
        }
        c
    }

    /// The run's whole iterations: the env-step budget rounded up to whole batches of
    /// `num_envs × num_steps`, at least one.
    pub fn iterations(&self) -> u64 {
        let per_iteration = (self.ppo.num_envs * self.ppo.num_steps).max(1) as u64;
        self.steps.div_ceil(per_iteration).max(1)
    }

    /// `strider train`'s configuration without a file: the defaults, keeping
    /// [`RECIPE_SNAPSHOTS`] snapshots to select the exported policy among, with
    /// [`RECIPE_MLP`] layers for the MLP methods.
    pub fn recipe() -> TrainConfig {
        TrainConfig {
            snapshots: RECIPE_SNAPSHOTS,
            net: NetConfig {
                mlp: RECIPE_MLP.to_vec(),
                ..NetConfig::default()
            },
            ..TrainConfig::default()
        }
    }

    /// Reads a configuration file; a parse error names the file and the line.
    pub fn load(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::GnnEmbedding,
            steps: 20_000_000,
            seed: 1,
            tasks: vec!["train".into()],
            snapshots: 0,
            pool: None,
            net: NetConfig::default(),
            ppo: PpoConfig::default(),
            distill: DistillConfig::default(),
            init: InitConfig::default(),
        }
    }
}

/// What a config resolves to.
pub struct Setup {
    /// The selected tasks.
    pub tasks: Vec<strider_sim::family::Task>,
    /// Each skeleton among the tasks (a robot graph and control period), in the order the
    /// tasks first name them; one GNN's weights drive them all.
    pub skeletons: Vec<SkeletonSetup>,
    /// Robot names by id (the embedding table).
    pub robots: Vec<String>,
    /// Ground names by id.
    pub grounds: Vec<String>,
    /// Per robot of the pool, its skeleton's index (empty with one skeleton).
    pub robot_graph: Vec<u8>,
}

/// One skeleton of a run.
pub struct SkeletonSetup {
    /// The network on this skeleton's graph (every skeleton's laid out alike).
    pub model: Model,
    /// The run's tasks of this skeleton.
    pub tasks: Vec<strider_sim::family::Task>,
    /// The control period its blobs carry, µs.
    pub control_period_us: u32,
}

impl Setup {
    /// The first skeleton's network (a run of one skeleton: its network).
    pub fn model(&self) -> &Model {
        &self.skeletons[0].model
    }

    /// The policy blob of `params` with each skeleton's observation normaliser `norms`.
    pub fn export(&self, params: &[f32], norms: &[ObsNorm], note: &str) -> Result<Vec<u8>> {
        if norms.len() != self.skeletons.len() {
            bail!(
                "{} normalisers for {} skeletons",
                norms.len(),
                self.skeletons.len()
            );
        }
        let skeletons: Vec<(&Model, &ObsNorm, u32)> = self
            .skeletons
            .iter()
            .zip(norms)
            .map(|(s, n)| (&s.model, n, s.control_period_us))
            .collect();
        let names = (&self.robots[..], &self.grounds[..]);
        Model::export_skeletons(params, &skeletons, &self.robot_graph, names, note)
    }
}

/// Resolves a config: pool, tasks, their skeletons and the model's shape.
pub fn setup(cfg: &TrainConfig) -> Result<Setup> {
    use crate::blob_writer::{control_period_us, GraphBytes};
    let pool = load_pool(cfg.pool.as_deref())?;
    let tasks = resolve_tasks(&pool, &cfg.tasks)?;
    let skeleton_of = |r: &strider_sim::robot::RobotDesc| (GraphBytes::of(r), control_period_us(r));
    let mut keys: Vec<(GraphBytes, u32)> = Vec::new();
    let mut by_skeleton: Vec<Vec<strider_sim::family::Task>> = Vec::new();
    for t in &tasks {
        let key = skeleton_of(&t.robot);
        match keys.iter().position(|k| *k == key) {
            Some(i) => by_skeleton[i].push(t.clone()),
            None => {
                keys.push(key);
                by_skeleton.push(vec![t.clone()]);
            }
        }
    }
    let kind = cfg.method.kind();
    if by_skeleton.len() > 1 {
        several_skeletons_allowed(cfg, &by_skeleton)?;
    }
    let (mut robots, mut grounds) = (pool.robot_names(), pool.ground_names());
    if cfg.ppo.embed_dropout != 0.0 {
        any_rows_allowed(cfg, &robots, &grounds, by_skeleton.len())?;
        robots.push(ANY_ROW.to_owned());
        grounds.push(ANY_ROW.to_owned());
    }
    // The widest skeleton lays out the parameters; with several, the log-std block holds
    // every skeleton's joints (each skeleton its own action noise).
    let widest = by_skeleton
        .iter()
        .map(|ts| &ts[0].robot)
        .max_by_key(|r| r.num_joints())
        .expect("a task");
    let g = widest.graph();
    let log_std_len = if by_skeleton.len() > 1 {
        by_skeleton.iter().map(|ts| ts[0].robot.num_joints()).sum()
    } else {
        widest.num_joints()
    };
    let base = Model::new(Spec {
        kind,
        joints: log_std_len,
        hidden: cfg.net.hidden,
        rounds: cfg.net.rounds,
        layers: if kind == ModelKind::GnnEmbedding {
            cfg.net.head.clone()
        } else {
            cfg.net.mlp.clone()
        },
        robot_embed: cfg.net.robot_embed,
        env_embed: cfg.net.env_embed,
        update_layers: cfg.net.update_layers,
        node_embed: cfg.net.node_embed,
        node_rows: by_skeleton
            .iter()
            .map(|ts| ts[0].robot.num_joints() + 1)
            .sum(),
        critic: cfg.net.critic.clone(),
        robots: robots.len(),
        grounds: grounds.len(),
        edges: g.edges.clone(),
        slots: g.slots.clone(),
    });
    let mut skeletons = Vec::with_capacity(by_skeleton.len());
    let (mut log_std_at, mut node_row_at) = (0, 0);
    for ts in by_skeleton {
        let robot = &ts[0].robot;
        let model = if keys.len() == 1 {
            base.clone()
        } else {
            let g = robot.graph();
            let at = (log_std_at, node_row_at);
            let m = base.with_graph(robot.num_joints(), &g.edges, &g.slots, at)?;
            log_std_at += robot.num_joints();
            node_row_at += robot.num_joints() + 1;
            m
        };
        skeletons.push(SkeletonSetup {
            model,
            control_period_us: control_period_us(robot),
            tasks: ts,
        });
    }
    let robot_graph = if keys.len() > 1 {
        pool.family
            .robots
            .iter()
            .map(|(_, r)| {
                keys.iter()
                    .position(|k| *k == skeleton_of(r))
                    .map(|i| i as u8)
                    .with_context(|| {
                        format!(
                            "robot `{}` is of a skeleton none of the run's tasks trains; a policy of several skeletons needs a task of every pool robot's skeleton",
                            r.name
                        )
                    })
            })
            .collect::<Result<_>>()?
    } else {
        Vec::new()
    };
    Ok(Setup {
        tasks,
        skeletons,
        robots,
        grounds,
        robot_graph,
    })
}

/// Whether `cfg` may train tasks of several skeletons (`by_skeleton`, each skeleton's
/// tasks): only the GNN reads each robot's graph, and the teachers and the separate critic
/// read one skeleton's flat observation.
fn several_skeletons_allowed(
    cfg: &TrainConfig,
    by_skeleton: &[Vec<strider_sim::family::Task>],
) -> Result<()> {
    let examples = by_skeleton
        .iter()
        .map(|ts| format!("{} ({} joints)", ts[0].name, ts[0].robot.num_joints()))
        .collect::<Vec<_>>()
        .join(", ");
    if cfg.method != Method::GnnEmbedding {
        bail!(
            "the tasks span {} skeletons ({examples}); only gnn-embedding reads each robot's graph, {} needs tasks of one skeleton",
            by_skeleton.len(),
            cfg.method.name()
        );
    }
    if !cfg.net.critic.is_empty() {
        bail!("the tasks span {} skeletons ({examples}); [net] critic reads one skeleton's flat observation: leave it empty", by_skeleton.len());
    }
    if cfg.distill.teachers.is_some() {
        bail!("the tasks span {} skeletons ({examples}); [distill] teachers are not supported across skeletons", by_skeleton.len());
    }
    if cfg.init.policy.is_some() {
        bail!("the tasks span {} skeletons ({examples}); [init] policy is not supported across skeletons", by_skeleton.len());
    }
    Ok(())
}

/// Embedding dropout needs embeddings, one skeleton, and no pool row already named `any`.
fn any_rows_allowed(
    cfg: &TrainConfig,
    robots: &[String],
    grounds: &[String],
    skeletons: usize,
) -> Result<()> {
    let p = cfg.ppo.embed_dropout;
    if !(p > 0.0 && p <= 1.0) {
        bail!("[ppo] embed_dropout must lie in [0, 1], not {p}");
    }
    if cfg.method == Method::Mlp {
        bail!("[ppo] embed_dropout replaces embedding rows: method mlp has none");
    }
    if skeletons > 1 {
        bail!("[ppo] embed_dropout is not supported across skeletons");
    }
    if robots.iter().chain(grounds).any(|n| n == ANY_ROW) {
        bail!("[ppo] embed_dropout adds rows named `{ANY_ROW}`: the pool already has one");
    }
    Ok(())
}

/// The note a run's blobs carry (the same from `train` and `export`).
pub fn run_note(cfg: &TrainConfig, iteration: u64) -> String {
    format!(
        "strider {:?} seed {} iteration {}",
        cfg.method, cfg.seed, iteration
    )
}

/// A fresh learner for a resolved run of one skeleton: the model's initial parameters,
/// the run's worlds, the teachers of its `[distill]` section.
pub fn fresh_learner(s: &Setup, cfg: &TrainConfig) -> Result<Ppo> {
    if s.skeletons.len() > 1 {
        bail!("the run's tasks span {} skeletons", s.skeletons.len());
    }
    let (batch, world_tasks) = worlds(&s.tasks, cfg);
    let mut ppo = Ppo::new(
        s.model().clone(),
        cfg.ppo.clone(),
        batch,
        world_tasks,
        cfg.seed,
        cfg.steps,
    );
    crate::init::check(&cfg.init)?;
    crate::init::start_from_blob(&mut ppo, &cfg.init, (&s.robots, &s.grounds))?;
    ppo.teachers = teachers(cfg, &ppo)?;
    if let (Some(_), Some(v)) = (&ppo.teachers, cfg.distill.log_std) {
        let at = ppo.model.layout_log_std();
        let joints = ppo.model.spec.joints;
        ppo.learner.params[at..at + joints].fill(v as f32);
    }
    Ok(ppo)
}

/// A fresh learner for a resolved run of one skeleton or more ([`SharedPpo`]): the
/// `num_envs` worlds split between the skeletons as their tasks are (each skeleton's
/// tasks round-robin over its worlds), every skeleton the same iteration count.
pub fn fresh_shared(s: &Setup, cfg: &TrainConfig) -> Result<SharedPpo> {
    if s.skeletons.len() == 1 {
        return SharedPpo::new(vec![fresh_learner(s, cfg)?]);
    }
    let iterations = cfg.iterations();
    let (total, n) = (s.tasks.len(), cfg.ppo.num_envs);
    // Worlds as the tasks split; the first skeletons take an uneven split's remainder.
    let mut split: Vec<usize> = s
        .skeletons
        .iter()
        .map(|sk| n * sk.tasks.len() / total)
        .collect();
    let remainder = n - split.iter().sum::<usize>();
    for w in split.iter_mut().take(remainder) {
        *w += 1;
    }
    let mut parts = Vec::with_capacity(s.skeletons.len());
    for (k, (sk, &worlds_k)) in s.skeletons.iter().zip(&split).enumerate() {
        let mut part_cfg = cfg.clone();
        part_cfg.ppo.num_envs = worlds_k;
        part_cfg.seed = cfg.seed ^ ((k as u64) << 32);
        let (batch, world_tasks) = worlds(&sk.tasks, &part_cfg);
        parts.push(Ppo::new(
            sk.model.clone(),
            part_cfg.ppo.clone(),
            batch,
            world_tasks,
            part_cfg.seed,
            iterations * (worlds_k * cfg.ppo.num_steps) as u64,
        ));
    }
    SharedPpo::new(parts)
}

/// The run's teachers (none without `[distill] teachers`).
fn teachers(cfg: &TrainConfig, ppo: &Ppo) -> Result<Option<Teachers>> {
    distill::check(&cfg.distill)?;
    let Some(dir) = &cfg.distill.teachers else {
        return Ok(None);
    };
    let loaded = distill::load_teachers(dir, &ppo.task_names)?;
    let returns = loaded.iter().map(|t| t.mean_return).collect();
    let by_task = loaded.into_iter().map(|t| (t.task, t.blob)).collect();
    let dims = (ppo.model.spec.obs_dim(), ppo.model.spec.joints);
    let decay = cfg.distill.decay_steps.unwrap_or(cfg.steps);
    let phases = (decay, cfg.distill.pretrain_steps);
    let weight = (cfg.distill.coef, cfg.distill.floor);
    Teachers::new(by_task, &ppo.tasks, dims, weight, phases)
        .and_then(|t| t.gated(cfg.distill.gate, returns))
        .map(Some)
        .map_err(|e| anyhow::anyhow!("[distill] teachers in {}: {e}", dir.display()))
}

/// The worlds of a run: `num_envs` of them, tasks assigned round-robin (a balanced
/// schedule), seeded from the run's seed.
pub fn worlds(tasks: &[strider_sim::family::Task], cfg: &TrainConfig) -> (Batch, Vec<WorldTask>) {
    let n = cfg.ppo.num_envs;
    let task = |i: usize| &tasks[i % tasks.len()];
    let world_tasks = (0..n).map(|i| WorldTask::of(task(i))).collect();
    let descs: Vec<_> = (0..n)
        .map(|i| (task(i).robot.clone(), task(i).ground.clone()))
        .collect();
    (Batch::new(&descs, cfg.seed), world_tasks)
}

/// Set by Ctrl-C (SIGINT): the training loop writes its checkpoint and stops.
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Installs the process's one Ctrl-C handler (later runs in the same process, e.g. an
/// experiment's, share it: an interrupt stops whichever run is training).
fn watch_interrupts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Fails only if the embedding program installed its own handler; then that one
        // decides what Ctrl-C does.
        let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst));
    });
}

/// The error [`train`] returns when Ctrl-C stopped it; its checkpoint is written.
#[derive(Debug)]
pub struct Interrupted {
    /// The checkpoint's iteration.
    pub iteration: u64,
    /// The run directory.
    pub dir: PathBuf,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "interrupted: checkpoint at iteration {} written to {}; continue with --resume",
            self.iteration,
            self.dir.display()
        )
    }
}

impl std::error::Error for Interrupted {}

/// Trains `cfg` into the run directory `out` (or continues it from its checkpoint, bit for
/// bit, with `resume`), stopping early after `stop_after_iterations` if given.
pub fn train(
    mut cfg: TrainConfig,
    out: &Path,
    resume: bool,
    stop_after_iterations: Option<u64>,
    quiet: bool,
) -> Result<()> {
    if cfg.ppo.num_envs == 0 || cfg.ppo.num_steps == 0 || cfg.ppo.num_minibatches == 0 {
        bail!("ppo.num_envs, ppo.num_steps and ppo.num_minibatches must be positive");
    }
    let max = strider_runtime::blob::MAX_EMBED;
    if cfg.net.node_embed > max {
        bail!("[net] node_embed is {}: at most {max}", cfg.net.node_embed);
    }
    if cfg.net.node_embed > 0 && cfg.method != Method::GnnEmbedding {
        bail!("[net] node_embed is a GNN's: it needs method = \"gnn-embedding\"");
    }
    let s = setup(&cfg)?;
    one_world_per_task(&mut cfg, s.tasks.len());
    if cfg.steps == 0 {
        bail!("steps must be at least 1");
    }
    let per_iteration = (cfg.ppo.num_envs * cfg.ppo.num_steps) as u64;
    if !resume && !cfg.steps.is_multiple_of(per_iteration) {
        let iterations = cfg.steps.div_ceil(per_iteration);
        eprintln!(
            "{} env steps rounded up to {iterations} whole iterations of {per_iteration}: {} env steps",
            cfg.steps,
            iterations * per_iteration
        );
    }
    // Teachers load before anything is written: a bad `[distill]` leaves no run behind.
    let mut shared = fresh_shared(&s, &cfg)?;
    let task_names = shared.task_names();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if !resume {
        clear_selection(out)?;
        write_atomic(&out.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    }
    let mut last_returns = vec![f64::NAN; task_names.len()];
    let metrics_path = out.join("metrics.csv");
    let gated = cfg.distill.teachers.is_some() && cfg.distill.gate > 0.0;
    let early_stop = cfg.ppo.target_kl > 0.0;
    let mut kept = vec![metrics_header(&task_names, gated, early_stop)];
    // Seconds of training before this invocation: the last kept row's, so that `wall_s`
    // counts the run's training over every invocation.
    let mut wall_before = 0.0;
    if resume {
        last_returns = resume_from(out, &mut shared, last_returns.len())?;
        // Keep the metrics rows up to the checkpoint; the rest is recomputed identically.
        if let Ok(text) = std::fs::read_to_string(&metrics_path) {
            kept.extend(
                text.lines()
                    .skip(1)
                    .take(shared.iteration() as usize)
                    .map(str::to_owned),
            );
        }
        wall_before = kept
            .last()
            .and_then(|row| row.split(',').nth(2))
            .and_then(|w| w.parse::<f64>().ok())
            .unwrap_or(0.0);
    }
    write_atomic(&metrics_path, (kept.join("\n") + "\n").as_bytes())?;
    let mut csv = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .with_context(|| format!("opening {}", metrics_path.display()))?;

    watch_interrupts();
    let total = shared.total_iterations();
    let mut bar = Progress::new(shared.budget_env_steps(), shared.env_steps(), quiet);
    let start = std::time::Instant::now();
    let steps_at_start = shared.env_steps();
    let mut run_iterations = 0u64;
    while shared.iteration() < total {
        crate::init::apply_critic_warmup(&mut shared, &cfg.init, per_iteration);
        let m = shared.iterate();
        run_iterations += 1;
        if !m.policy_loss.is_finite()
            || !m.value_loss.is_finite()
            || shared.learner().params.iter().any(|p| !p.is_finite())
        {
            bail!("iteration {}: non-finite loss or parameters; the last good checkpoint in {} is kept", m.iteration, out.display());
        }
        let mean_ret = update_returns(&mut last_returns, &m);
        // With a distillation gate, how many tasks it holds the floor on from now.
        let held = gated.then(|| shared.parts.iter().map(Ppo::distill_held).sum::<usize>());
        let mut row = metrics_row(
            &m,
            wall_before + start.elapsed().as_secs_f64(),
            mean_ret,
            &last_returns,
        );
        if let Some(h) = held {
            row.push_str(&format!(",{h}"));
        }
        if early_stop {
            row.push_str(&format!(",{}", m.epochs));
        }
        writeln!(csv, "{row}")?;
        csv.flush()?;
        bar.update(m.env_steps, mean_ret, held);
        let stop = stop_after_iterations.is_some_and(|k| run_iterations >= k);
        let interrupt = INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst);
        let snapshot = crate::select::is_snapshot(m.iteration, total, cfg.snapshots);
        if m.iteration.is_multiple_of(10) || m.iteration == total || stop || interrupt || snapshot {
            let note = run_note(&cfg, shared.iteration());
            let title = format!("{}, seed {}", cfg.method.name(), cfg.seed);
            let blob = checkpoint::save(out, &shared, &s, &last_returns, &note, &title)?;
            if snapshot {
                std::fs::create_dir_all(crate::select::snapshot_dir(out))?;
                write_atomic(&crate::select::snapshot_path(out, m.iteration), &blob)?;
            }
        }
        if interrupt {
            bar.finish();
            return Err(Interrupted {
                iteration: m.iteration,
                dir: out.to_path_buf(),
            }
            .into());
        }
        if stop {
            break;
        }
    }
    bar.finish();
    let secs = start.elapsed().as_secs_f64();
    let done = shared.env_steps() - steps_at_start;
    eprintln!(
        "trained {} for {} env steps in {:.1} s ({:.0} env-steps/s), now at iteration {}/{}; wrote {}",
        cfg.method.name(), done, secs, done as f64 / secs.max(1e-9), shared.iteration(), total, out.display()
    );
    Ok(())
}

/// A fresh run in `out` drops the snapshots and the selection an earlier run left there, so
/// that selection only ever chooses among this run's blobs.
fn clear_selection(out: &Path) -> Result<()> {
    let dir = crate::select::snapshot_dir(out);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    for name in ["selected.blob", "selection.json"] {
        let p = out.join(name);
        if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    Ok(())
}

/// Every task needs a world: with more tasks than worlds, one world per task, keeping the
/// samples per iteration about the same.
fn one_world_per_task(cfg: &mut TrainConfig, tasks: usize) {
    if cfg.ppo.num_envs < tasks {
        let per_iteration = cfg.ppo.num_envs * cfg.ppo.num_steps;
        cfg.ppo.num_envs = tasks;
        cfg.ppo.num_steps = (per_iteration / tasks).max(1);
        eprintln!(
            "{} tasks: using {} worlds × {} steps per iteration",
            tasks, cfg.ppo.num_envs, cfg.ppo.num_steps
        );
    }
}

/// Restores `shared` from the checkpoint in `out`; returns the last returns per task.
fn resume_from(out: &Path, shared: &mut SharedPpo, tasks: usize) -> Result<Vec<f64>> {
    let p = out.join("checkpoint.json");
    let ck = checkpoint::load(&p).context("--resume")?;
    if ck.last_returns.len() != tasks {
        bail!("{}: does not match the run's configuration", p.display());
    }
    let last_returns = checkpoint::restore(&p, ck, shared)?;
    eprintln!(
        "resuming {} at iteration {} ({} env steps)",
        out.display(),
        shared.iteration(),
        shared.env_steps()
    );
    Ok(last_returns)
}

/// `metrics.csv`'s header: the iteration's metrics, then one return column per task, then
/// with a distillation gate the number of tasks it holds the floor on after the iteration,
/// then with `target_kl` the epochs the update ran.
fn metrics_header(task_names: &[String], gated: bool, early_stop: bool) -> String {
    let mut header = String::from("iteration,env_steps,wall_s,mean_return,policy_loss,value_loss,entropy,approx_kl,clipfrac,explained_variance,learning_rate,rollout_s,update_s,distill_loss");
    for t in task_names {
        header.push_str(&format!(",return:{t}"));
    }
    if gated {
        header.push_str(",distill_held");
    }
    if early_stop {
        header.push_str(",epochs");
    }
    header
}

/// Takes each task's mean return of the episodes finished in this iteration (tasks with
/// none keep their last); returns the mean over tasks with a finite return.
fn update_returns(last_returns: &mut [f64], m: &Metrics) -> f64 {
    for (k, e) in m.episodes.iter().enumerate() {
        if e.1 > 0 {
            last_returns[k] = e.0 / e.1 as f64;
        }
    }
    let finite: Vec<f64> = last_returns
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if finite.is_empty() {
        f64::NAN
    } else {
        finite.iter().sum::<f64>() / finite.len() as f64
    }
}

/// One row of `metrics.csv`.
fn metrics_row(m: &Metrics, wall_s: f64, mean_ret: f64, last_returns: &[f64]) -> String {
    let mut line = format!(
        "{},{},{:.3},{:.3},{:.6},{:.6},{:.5},{:.6},{:.5},{:.5},{:.3e},{:.3},{:.3},{:.6}",
        m.iteration,
        m.env_steps,
        wall_s,
        mean_ret,
        m.policy_loss,
        m.value_loss,
        m.entropy,
        m.approx_kl,
        m.clipfrac,
        m.explained_variance,
        m.learning_rate,
        m.rollout_s,
        m.update_s,
        m.distill_loss
    );
    for r in last_returns {
        line.push_str(&format!(",{r:.3}"));
    }
    line
}

/// Training progress: a bar on a terminal; off one (a log file, CI, `nohup`), a line every
/// 10 s with what is done, what is left and the expected time; nothing with `quiet`.
struct Progress {
    bar: indicatif::ProgressBar,
    /// Off a terminal: the budget, when and where the run started, the last line's time.
    lines: Option<(u64, std::time::Instant, u64, std::time::Instant)>,
}

impl Progress {
    fn new(steps: u64, done: u64, quiet: bool) -> Progress {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bar = if quiet || !terminal {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(steps)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} env steps, {per_sec}, ETA {eta} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(done.min(steps));
        let now = std::time::Instant::now();
        Progress {
            bar,
            lines: (!quiet && !terminal).then_some((steps, now, done, now)),
        }
    }

    fn update(&mut self, env_steps: u64, mean_return: f64, held: Option<usize>) {
        self.bar
            .set_position(env_steps.min(self.bar.length().unwrap_or(u64::MAX)));
        let held = held.map_or_else(String::new, |h| format!(", floor held on {h} tasks"));
        self.bar
            .set_message(format!("return {mean_return:.1}{held}"));
        let Some((steps, start, at_start, last)) = self.lines.as_mut() else {
            return;
        };
        if last.elapsed().as_secs_f64() < 10.0 && env_steps < *steps {
            return;
        }
        *last = std::time::Instant::now();
        let rate = (env_steps - *at_start) as f64 / start.elapsed().as_secs_f64().max(1e-9);
        let left = steps.saturating_sub(env_steps) as f64 / rate.max(1e-9);
        eprintln!(
            "{env_steps}/{steps} env steps ({:.0} %), {rate:.0} env-steps/s, mean return {mean_return:.1}{held}, about {left:.0} s left",
            100.0 * env_steps.min(*steps) as f64 / (*steps).max(1) as f64
        );
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
