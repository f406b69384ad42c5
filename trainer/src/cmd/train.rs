//! `strider train`: flags over a config file, then [`strider::train::train`].

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use strider::train::{train, Method, TrainConfig};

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
    /// long run into pieces; continue with `--resume`.
    #[arg(long)]
    stop_after_iterations: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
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
        TrainConfig::load(&a.out.join("config.toml")).context("--resume")?
    } else {
        let mut cfg = match &a.config {
            Some(p) => TrainConfig::load(p)?,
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
