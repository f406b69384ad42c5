//! `strider select`: a run's best snapshot, by its score on the run's own tasks with
//! episodes of its own, into `RUN/selected.blob`.

use anyhow::{bail, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use strider::score::Specialists;
use strider::select::{select, Selection, DEFAULT_EPISODES};
use strider::train::TrainConfig;

/// Options of `select`.
#[derive(Args)]
pub struct SelectArgs {
    /// The run directory (its `config.toml` and `snapshots/`).
    #[arg(long)]
    run: PathBuf,
    /// `specialists.json` files whose returns normalise each task's score (default: the
    /// run's `[distill] teachers`, if it has them; otherwise the score is the mean return).
    #[arg(long)]
    specialists: Vec<PathBuf>,
    /// Episodes per task and snapshot.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = DEFAULT_EPISODES)]
    episodes: usize,
    /// Print the selection as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `select`.
pub fn run(a: SelectArgs) -> Result<()> {
    let config = a.run.join("config.toml");
    if !config.exists() {
        bail!("{}: no config.toml (not a run directory)", a.run.display());
    }
    let cfg = TrainConfig::load(&config)?;
    let s = select_run(&a.run, &cfg, &a.specialists, a.episodes, a.json)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    print_selection(&s);
    println!("wrote {}", a.run.join("selected.blob").display());
    Ok(())
}

/// Selects among the snapshots of the run `cfg` trained in `run`, scored against
/// `specialists` (none given: the run's `[distill] teachers`' `specialists.json`, where they
/// have one; otherwise the score is the mean return).
pub(crate) fn select_run(
    run: &Path,
    cfg: &TrainConfig,
    specialists: &[PathBuf],
    episodes: usize,
    quiet: bool,
) -> Result<Selection> {
    let tasks = strider::train::setup(cfg)?.tasks;
    let paths: Vec<PathBuf> = if specialists.is_empty() {
        cfg.distill
            .teachers
            .iter()
            .map(|d| d.join("specialists.json"))
            .filter(|p| p.exists())
            .collect()
    } else {
        specialists.to_vec()
    };
    let specialists = (!paths.is_empty())
        .then(|| Specialists::load(&paths))
        .transpose()?;
    select(run, &tasks, specialists.as_ref(), episodes, quiet)
}

/// Prints every candidate's score, the chosen one marked.
pub(crate) fn print_selection(s: &Selection) {
    println!(
        "{} ({} episodes per task, seeds from {})",
        s.criterion, s.episodes, s.seed
    );
    println!("{:>10} {:>8} {:>12}", "iteration", "score", "mean return");
    for c in &s.candidates {
        let mark = if c.iteration == s.selected {
            " <- selected"
        } else {
            ""
        };
        println!(
            "{:>10} {:>8.3} {:>12.1}{mark}",
            c.iteration, c.score, c.mean_return
        );
    }
}
