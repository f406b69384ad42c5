//! `strider train`: PPO for one method over a set of tasks, into a run directory with the
//! resolved config, `metrics.csv`, an atomically written checkpoint and the exported
//! `policy.blob`.

use crate::model::{Model, Spec};
use crate::ppo::{Ppo, PpoConfig, WorldTask};
use crate::util::{load_pool, write_atomic};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use std::io::Write;
use std::path::PathBuf;
use strider_runtime::blob::ModelKind;
use strider_sim::batch::Batch;
use strider_sim::env::EnvConfig;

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
    fn kind(self) -> ModelKind {
        match self {
            Method::GnnEmbedding => ModelKind::GnnEmbedding,
            Method::Mlp => ModelKind::Mlp,
            Method::HcpI => ModelKind::MlpRobotEmbedding,
            Method::MlpEmbedding => ModelKind::MlpEmbedding,
        }
    }
}

/// Network sizes (defaults: the paper's H 64, T 3, embeddings 16 + 16).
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
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            hidden: 64,
            rounds: 3,
            head: vec![64],
            mlp: vec![64, 64],
            robot_embed: 16,
            env_embed: 16,
        }
    }
}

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
    /// Pool file (default: the shipped pool).
    pub pool: Option<PathBuf>,
    /// Network sizes.
    pub net: NetConfig,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::GnnEmbedding,
            steps: 1_000_000,
            seed: 1,
            tasks: vec!["train".into()],
            pool: None,
            net: NetConfig::default(),
            ppo: PpoConfig::default(),
        }
    }
}

/// Options of `train`.
#[derive(Args)]
pub struct TrainArgs {
    /// Config file (TOML); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Method.
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// Env-step budget.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Tasks: `train`, `unseen` or `ROBOT:GROUND[,ROBOT:GROUND…]`.
    #[arg(long)]
    tasks: Option<String>,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in `--out` from its checkpoint, bit for bit (the configuration comes
    /// from the run directory).
    #[arg(long)]
    resume: bool,
    /// Stop (with a checkpoint) after this many iterations of this invocation — to split a
    /// long run across sessions; continue with `--resume`.
    #[arg(long)]
    stop_after_iterations: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Expands task selectors into task names.
pub fn resolve_tasks(
    pool: &strider_sim::family::Pool,
    selectors: &[String],
) -> Result<Vec<strider_sim::family::Task>> {
    let mut out = Vec::new();
    for s in selectors {
        match s.as_str() {
            "train" | "unseen" => out.extend(pool.split(s).map_err(anyhow::Error::msg)?),
            list => {
                for t in list.split(',').filter(|t| !t.is_empty()) {
                    out.push(pool.task(t).map_err(anyhow::Error::msg)?);
                }
            }
        }
    }
    if out.is_empty() {
        bail!("no tasks selected");
    }
    Ok(out)
}

/// What a config resolves to.
pub struct Setup {
    /// The selected tasks.
    pub tasks: Vec<strider_sim::family::Task>,
    /// The network.
    pub model: Model,
    /// Robot names by id (the embedding table).
    pub robots: Vec<String>,
    /// Ground names by id.
    pub grounds: Vec<String>,
}

/// Resolves a config: pool, tasks and the model's shape.
pub fn setup(cfg: &TrainConfig) -> Result<Setup> {
    let pool = load_pool(cfg.pool.as_deref())?;
    let tasks = resolve_tasks(&pool, &cfg.tasks)?;
    let robot0 = &tasks[0].robot;
    if tasks
        .iter()
        .any(|t| t.robot.num_joints() != robot0.num_joints())
    {
        bail!("all tasks of one run need the same number of joints");
    }
    let robots = pool.robot_names();
    let grounds = pool.ground_names();
    let g = robot0.graph();
    let kind = cfg.method.kind();
    let spec = Spec {
        kind,
        joints: robot0.num_joints(),
        hidden: cfg.net.hidden,
        rounds: cfg.net.rounds,
        layers: if kind == ModelKind::GnnEmbedding {
            cfg.net.head.clone()
        } else {
            cfg.net.mlp.clone()
        },
        robot_embed: cfg.net.robot_embed,
        env_embed: cfg.net.env_embed,
        robots: robots.len(),
        grounds: grounds.len(),
        edges: g.edges.clone(),
        slots: g.slots.clone(),
    };
    Ok(Setup {
        model: Model::new(spec),
        tasks,
        robots,
        grounds,
    })
}

/// The note a run's blobs carry (the same from `train` and `export`).
fn run_note(cfg: &TrainConfig, iteration: u64) -> String {
    format!(
        "strider {:?} seed {} iteration {}",
        cfg.method, cfg.seed, iteration
    )
}

/// A fresh learner for a resolved run: the model's initial parameters, the run's worlds.
pub fn fresh_learner(s: &Setup, cfg: &TrainConfig) -> Ppo {
    let (batch, world_tasks) = worlds(&s.tasks, cfg);
    Ppo::new(
        s.model.clone(),
        cfg.ppo.clone(),
        batch,
        world_tasks,
        cfg.seed,
        cfg.steps,
    )
}

/// The worlds of a run: `num_envs` of them, tasks assigned round-robin (a balanced
/// schedule), seeded from the run's seed.
pub fn worlds(tasks: &[strider_sim::family::Task], cfg: &TrainConfig) -> (Batch, Vec<WorldTask>) {
    let n = cfg.ppo.num_envs;
    let task = |i: usize| &tasks[i % tasks.len()];
    let world_tasks = (0..n)
        .map(|i| WorldTask {
            name: task(i).name.clone(),
            robot: task(i).robot_id as usize,
            ground: task(i).ground_id as usize,
        })
        .collect();
    let descs: Vec<_> = (0..n)
        .map(|i| (task(i).robot.clone(), task(i).ground.clone()))
        .collect();
    (
        Batch::new(&descs, &EnvConfig::default(), cfg.seed),
        world_tasks,
    )
}

/// Options of `export`.
#[derive(Args)]
pub struct ExportArgs {
    /// A run directory (with `config.toml` and `checkpoint.json`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The blob to write.
    #[arg(long)]
    out: PathBuf,
}

/// Runs `export`: the checkpoint's policy into a blob.
pub fn export(a: ExportArgs) -> Result<()> {
    let cfg_path = a.checkpoint.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("cannot read {}", cfg_path.display()))?;
    let cfg: TrainConfig = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: {}", cfg_path.display(), e.to_string().trim_end()))?;
    let ck_path = a.checkpoint.join("checkpoint.json");
    let ck =
        std::fs::read(&ck_path).with_context(|| format!("cannot read {}", ck_path.display()))?;
    let learner = serde_json::from_slice::<Checkpoint>(&ck)
        .with_context(|| format!("{}: not a strider checkpoint", ck_path.display()))?
        .learner;
    let s = setup(&cfg)?;
    if learner.params.len() != s.model.layout.len {
        bail!(
            "{}: {} parameters, the config's model has {}",
            ck_path.display(),
            learner.params.len(),
            s.model.layout.len
        );
    }
    let norm = crate::model::ObsNorm {
        mean: learner.obs_stat.mean.iter().map(|&v| v as f32).collect(),
        var: learner.obs_stat.var.iter().map(|&v| v as f32).collect(),
        clip: cfg.ppo.obs_clip as f32,
        eps: 1e-8,
    };
    let blob = s.model.export(
        &learner.params,
        &norm,
        &s.robots,
        &s.grounds,
        8000,
        &run_note(&cfg, learner.iteration),
    )?;
    write_atomic(&a.out, &blob)?;
    eprintln!(
        "wrote {} ({} bytes, iteration {}, {} env steps)",
        a.out.display(),
        blob.len(),
        learner.iteration,
        learner.env_steps
    );
    Ok(())
}

/// Everything a resumed run needs, written atomically into `checkpoint.json`.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct Checkpoint {
    /// The learner (parameters, Adam, normalisers, counters).
    pub learner: crate::ppo::Learner,
    /// Each world's episode index and actions since its reset.
    pub worlds: Vec<strider_sim::batch::WorldSnapshot>,
    /// Last known mean return per task (the metrics' columns).
    pub last_returns: Vec<f64>,
}

fn save(
    out: &std::path::Path,
    ppo: &Ppo,
    last_returns: &[f64],
    cfg: &TrainConfig,
    robots: &[String],
    grounds: &[String],
) -> Result<()> {
    let ck = Checkpoint {
        learner: ppo.learner.clone(),
        worlds: ppo.batch.snapshot(),
        last_returns: last_returns.to_vec(),
    };
    write_atomic(&out.join("checkpoint.json"), &serde_json::to_vec(&ck)?)?;
    let blob = ppo.model.export(
        &ppo.learner.params,
        &ppo.obs_norm(),
        robots,
        grounds,
        8000,
        &run_note(cfg, ppo.learner.iteration),
    )?;
    write_atomic(&out.join("policy.blob"), &blob)?;
    // The plot is a convenience: a missing font must not stop a training run.
    if let Err(e) = crate::plot::write_curves(out, &format!("{:?}, seed {}", cfg.method, cfg.seed))
    {
        eprintln!("warning: curves.png not written: {e:#}");
    }
    Ok(())
}

/// Runs `train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let resume = a.resume;
    let cfg = if resume {
        if a.config.is_some()
            || a.method.is_some()
            || a.steps.is_some()
            || a.seed.is_some()
            || a.tasks.is_some()
        {
            bail!("--resume takes the configuration from {}/config.toml; drop --config, --method, --steps, --seed and --tasks", a.out.display());
        }
        let p = a.out.join("config.toml");
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("--resume: cannot read {}", p.display()))?;
        toml::from_str::<TrainConfig>(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", p.display(), e.to_string().trim_end()))?
    } else {
        let mut cfg = match &a.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read {}", p.display()))?;
                toml::from_str::<TrainConfig>(&text)
                    .map_err(|e| anyhow::anyhow!("{}: {}", p.display(), e.to_string().trim_end()))?
            }
            None => TrainConfig::default(),
        };
        if let Some(m) = a.method {
            cfg.method = m;
        }
        if let Some(s) = a.steps {
            cfg.steps = s;
        }
        if let Some(s) = a.seed {
            cfg.seed = s;
        }
        if let Some(t) = &a.tasks {
            cfg.tasks = vec![t.clone()];
        }
        cfg
    };
    train(cfg, &a.out, resume, a.stop_after_iterations, a.quiet)
}

/// Trains `cfg` into the run directory `out` (or continues it from its checkpoint, bit for
/// bit, with `resume`), stopping early after `stop_after_iterations` if given.
pub fn train(
    mut cfg: TrainConfig,
    out: &std::path::Path,
    resume: bool,
    stop_after_iterations: Option<u64>,
    quiet: bool,
) -> Result<()> {
    if cfg.ppo.num_envs == 0 || cfg.ppo.num_steps == 0 || cfg.ppo.num_minibatches == 0 {
        bail!("ppo.num_envs, ppo.num_steps and ppo.num_minibatches must be positive");
    }
    let Setup {
        tasks,
        model,
        robots,
        grounds,
    } = setup(&cfg)?;
    // Every task needs a world: with more tasks than worlds, use one world per task and
    // keep the samples per iteration about the same.
    if cfg.ppo.num_envs < tasks.len() {
        let per_iteration = cfg.ppo.num_envs * cfg.ppo.num_steps;
        cfg.ppo.num_envs = tasks.len();
        cfg.ppo.num_steps = (per_iteration / tasks.len()).max(1);
        eprintln!(
            "{} tasks: using {} worlds × {} steps per iteration",
            tasks.len(),
            cfg.ppo.num_envs,
            cfg.ppo.num_steps
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if !resume {
        write_atomic(&out.join("config.toml"), toml::to_string(&cfg)?.as_bytes())?;
    }
    let (batch, world_tasks) = worlds(&tasks, &cfg);
    let mut ppo = Ppo::new(
        model,
        cfg.ppo.clone(),
        batch,
        world_tasks,
        cfg.seed,
        cfg.steps,
    );
    let mut last_returns = vec![f64::NAN; ppo.task_names.len()];

    let metrics_path = out.join("metrics.csv");
    let mut header = String::from("iteration,env_steps,wall_s,mean_return,policy_loss,value_loss,entropy,approx_kl,clipfrac,explained_variance,learning_rate,rollout_s,update_s");
    for t in &ppo.task_names {
        header.push_str(&format!(",return:{t}"));
    }
    let mut kept = vec![header.clone()];
    if resume {
        let p = out.join("checkpoint.json");
        let bytes =
            std::fs::read(&p).with_context(|| format!("--resume: cannot read {}", p.display()))?;
        let ck: Checkpoint = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not a strider checkpoint", p.display()))?;
        if ck.learner.params.len() != ppo.model.layout.len
            || ck.last_returns.len() != last_returns.len()
        {
            bail!("{}: does not match the run's configuration", p.display());
        }
        ppo.batch
            .restore(&ck.worlds)
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        ppo.learner = ck.learner;
        last_returns = ck.last_returns;
        // Keep the metrics rows up to the checkpoint; the rest is recomputed identically.
        if let Ok(text) = std::fs::read_to_string(&metrics_path) {
            kept.extend(
                text.lines()
                    .skip(1)
                    .take(ppo.learner.iteration as usize)
                    .map(str::to_owned),
            );
        }
        eprintln!(
            "resuming {} at iteration {} ({} env steps)",
            out.display(),
            ppo.learner.iteration,
            ppo.learner.env_steps
        );
    }
    write_atomic(&metrics_path, (kept.join("\n") + "\n").as_bytes())?;
    let mut csv = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .with_context(|| format!("opening {}", metrics_path.display()))?;

    let interrupted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        // A second handler registration (tests call run twice in one process) is harmless.
        let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
    }
    let total = ppo.total_iterations();
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(cfg.steps)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} env steps, {per_sec}, ETA {eta} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(ppo.learner.env_steps.min(cfg.steps));
    let start = std::time::Instant::now();
    let steps_at_start = ppo.learner.env_steps;
    let mut run_iterations = 0u64;
    while ppo.learner.iteration < total {
        let m = ppo.iterate();
        run_iterations += 1;
        if !m.policy_loss.is_finite()
            || !m.value_loss.is_finite()
            || ppo.learner.params.iter().any(|p| !p.is_finite())
        {
            bail!("iteration {}: non-finite loss or parameters; the last good checkpoint in {} is kept", m.iteration, out.display());
        }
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
        let mean_ret = if finite.is_empty() {
            f64::NAN
        } else {
            finite.iter().sum::<f64>() / finite.len() as f64
        };
        let mut line = format!(
            "{},{},{:.3},{:.3},{:.6},{:.6},{:.5},{:.6},{:.5},{:.5},{:.3e},{:.3},{:.3}",
            m.iteration,
            m.env_steps,
            start.elapsed().as_secs_f64(),
            mean_ret,
            m.policy_loss,
            m.value_loss,
            m.entropy,
            m.approx_kl,
            m.clipfrac,
            m.explained_variance,
            m.learning_rate,
            m.rollout_s,
            m.update_s
        );
        for r in &last_returns {
            line.push_str(&format!(",{r:.3}"));
        }
        writeln!(csv, "{line}")?;
        csv.flush()?;
        bar.set_position(m.env_steps.min(cfg.steps));
        bar.set_message(format!("return {mean_ret:.1}"));
        let stop = stop_after_iterations.is_some_and(|k| run_iterations >= k);
        let interrupt = interrupted.load(std::sync::atomic::Ordering::SeqCst);
        if m.iteration.is_multiple_of(10) || m.iteration == total || stop || interrupt {
            save(out, &ppo, &last_returns, &cfg, &robots, &grounds)?;
        }
        if interrupt {
            bar.finish_and_clear();
            eprintln!(
                "interrupted: checkpoint at iteration {} written to {}; continue with --resume",
                m.iteration,
                out.display()
            );
            std::process::exit(130);
        }
        if stop {
            break;
        }
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let done = ppo.learner.env_steps - steps_at_start;
    eprintln!(
        "trained {:?} for {} env steps in {:.1} s ({:.0} env-steps/s), now at iteration {}/{}; wrote {}",
        cfg.method, done, secs, done as f64 / secs.max(1e-9), ppo.learner.iteration, total, out.display()
    );
    Ok(())
}
