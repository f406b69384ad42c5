//! `strider train`: flags over a config file, then [`strider::train::train`].

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use strider::checkpoint;
use strider::select::DEFAULT_EPISODES;
use strider::train::{train, Method, TrainConfig};

/// Options of `train`. Without `--config`, the multitask recipe: gnn-embedding (H 32, T 2,
/// a 128 × 128 head) on the training split, 20,000,000 env steps, seed 1, 40 worlds × 128
/// steps, 8 minibatches, the KL-adaptive learning rate, 8 snapshots (docs/trainer.md);
/// flags override the file. A run that keeps snapshots ends by selecting the best of them
/// into `OUT/selected.blob`, as `strider select` does.
#[derive(Args)]
pub struct TrainArgs {
    /// Config file (TOML); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Method [default: gnn-embedding].
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// Env-step budget, rounded up to whole iterations [default: 20000000].
    #[arg(long, value_parser = crate::cmd::positive::<u64>)]
    steps: Option<u64>,
    /// Seed [default: 1].
    #[arg(long)]
    seed: Option<u64>,
    /// Tasks: `train`, `unseen` or `ROBOT:GROUND[,ROBOT:GROUND…]` [default: train].
    #[arg(long)]
    tasks: Option<String>,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in `--out` from its checkpoint, bit for bit (the configuration comes
    /// from the run directory).
    #[arg(long, conflicts_with_all = ["config", "method", "steps", "seed", "tasks", "overwrite"])]
    resume: bool,
    /// Replace the run `--out` holds (without it, a directory holding a run is refused).
    #[arg(long)]
    overwrite: bool,
    /// Stop (with a checkpoint) after this many iterations of this invocation — to split a
    /// long run into pieces; continue with `--resume`.
    #[arg(long, value_parser = crate::cmd::positive::<u64>)]
    stop_after_iterations: Option<u64>,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
}

/// Runs `train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let resume = a.resume;
    let cfg = if resume {
        TrainConfig::load(&a.out.join("config.toml")).context("--resume")?
    } else {
        refuse_or_clear(&a.out, a.overwrite)?;
        let mut cfg = match &a.config {
            Some(p) => TrainConfig::load(p)?,
            None => TrainConfig::recipe(),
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
    let snapshots = cfg.snapshots;
    train(cfg, &a.out, resume, a.stop_after_iterations, a.quiet)?;
    if snapshots > 0 {
        select_if_finished(&a.out, a.quiet)?;
    }
    Ok(())
}

/// Once the run in `out` has written its last iteration's snapshot, selects the best
/// snapshot into `OUT/selected.blob` (a run stopped early selects when it finishes).
fn select_if_finished(out: &Path, quiet: bool) -> Result<()> {
    let cfg = TrainConfig::load(&out.join("config.toml"))?;
    if !strider::select::snapshot_path(out, cfg.iterations()).exists() {
        return Ok(());
    }
    if !quiet {
        eprintln!("selecting the exported policy among the run's snapshots");
    }
    let s = super::select::select_run(out, &cfg, &[], DEFAULT_EPISODES, quiet)?;
    if !quiet {
        super::select::print_selection(&s);
        println!(
            "wrote {} (iteration {}; the last iteration's is policy.blob)",
            out.join("selected.blob").display(),
            s.selected
        );
    }
    Ok(())
}

/// A directory that holds a run's checkpoint is refused, untouched — unless `overwrite`,
/// which removes the checkpoint first (so that a later `--resume` cannot mix two runs).
fn refuse_or_clear(out: &Path, overwrite: bool) -> Result<()> {
    let path = out.join("checkpoint.json");
    if !path.exists() {
        return Ok(());
    }
    if !overwrite {
        let at = match checkpoint::load(&path) {
            Ok(ck) => format!(
                " (at iteration {}, {} env steps)",
                ck.learner.iteration, ck.learner.env_steps
            ),
            Err(_) => String::new(),
        };
        bail!(
            "{} holds a training run{at}; continue it with --resume, or replace it with --overwrite (nothing was changed)",
            out.display()
        );
    }
    std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))
}
