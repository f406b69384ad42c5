//! `strider export`: a run's checkpoint into a policy blob.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use strider::checkpoint::Checkpoint;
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
    let norm = strider::model::ObsNorm {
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
