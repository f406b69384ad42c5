//! `strider export`: a run's checkpoint into a policy blob.

use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;
use strider::blob_writer::CONTROL_PERIOD_US;
use strider::checkpoint;
use strider::files::write_atomic;
use strider::train::{run_note, setup, TrainConfig};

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
pub fn run(a: ExportArgs) -> Result<()> {
    let cfg = TrainConfig::load(&a.checkpoint.join("config.toml"))?;
    let ck_path = a.checkpoint.join("checkpoint.json");
    let learner = checkpoint::load(&ck_path)?.learner;
    let s = setup(&cfg)?;
    if learner.params.len() != s.model.layout.len {
        bail!(
            "{}: {} parameters, the config's model has {}",
            ck_path.display(),
            learner.params.len(),
            s.model.layout.len
        );
    }
    let blob = s.model.export(
        &learner.params,
        &learner.obs_stat.normaliser(cfg.ppo.obs_clip),
        &s.robots,
        &s.grounds,
        CONTROL_PERIOD_US,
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
