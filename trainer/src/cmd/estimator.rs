//! `strider estimator`: fits a ground estimator to a policy blob (labelled rollouts in the
//! simulator, `strider::estimator`) and writes the blob with it (format version 5), so that
//! a controller told no ground (TaskSelect ground 0xFFFF) picks the ground embedding itself.

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use strider::estimator::{fit, FitConfig};
use strider::files::write_atomic;
use strider_runtime::blob::{MAX_ESTIMATOR_LAYERS, MAX_ESTIMATOR_WINDOW};

/// Options of `estimator`.
#[derive(Args)]
pub struct EstimatorArgs {
    /// The policy blob (it needs a ground embedding; an estimator it has is replaced).
    #[arg(long)]
    policy: PathBuf,
    /// Where the blob with the estimator goes.
    #[arg(long)]
    out: PathBuf,
    /// Pool file whose robots and grounds the rollouts use (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// Control steps the estimator reads (1 to 16).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u8).range(1..=MAX_ESTIMATOR_WINDOW as i64))]
    window: u8,
    /// Hidden layer widths, comma-separated (at most 2 layers; empty: linear).
    #[arg(long, value_delimiter = ',', default_value = "64")]
    hidden: Vec<u16>,
    /// Weight of the past in the running average of the logits the estimate is chosen by,
    /// in [0, 1) (0: from the current window alone).
    #[arg(long, default_value_t = 0.9, value_parser = smoothing)]
    smoothing: f32,
    /// Episodes per robot and pool ground, per round.
    #[arg(long, default_value_t = 4)]
    episodes: usize,
    /// Course episodes (three grounds in a random order) per robot, per round.
    #[arg(long, default_value_t = 8)]
    course_episodes: usize,
    /// Rounds of rollouts: from the second on, a third of the episodes drive with the
    /// previous round's estimate.
    #[arg(long, default_value_t = 2, value_parser = crate::cmd::positive::<usize>)]
    rounds: usize,
    /// Passes over the data per round.
    #[arg(long, default_value_t = 15, value_parser = crate::cmd::positive::<usize>)]
    epochs: usize,
    /// Seed of the rollouts and the initial weights.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

/// A smoothing weight: a number in [0, 1).
fn smoothing(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(x) if (0.0..1.0).contains(&x) => Ok(x),
        _ => Err(format!("{s:?} is not a number in [0, 1)")),
    }
}

/// Runs `estimator`.
pub fn run(a: EstimatorArgs) -> Result<()> {
    if a.hidden.len() > MAX_ESTIMATOR_LAYERS || a.hidden.contains(&0) {
        bail!("--hidden: at most {MAX_ESTIMATOR_LAYERS} layers, each of 1 unit or more");
    }
    if a.episodes == 0 && a.course_episodes == 0 {
        bail!("--episodes and --course-episodes are both 0: no rollouts to learn from");
    }
    let pool = strider::tasks::load_pool(a.pool.as_deref())?;
    let blob = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &blob)?;
    let cfg = FitConfig {
        window: a.window,
        hidden: a.hidden.clone(),
        smoothing: a.smoothing,
        episodes: a.episodes,
        course_episodes: a.course_episodes,
        rounds: a.rounds,
        epochs: a.epochs,
        seed: a.seed,
        ..FitConfig::default()
    };
    let started = std::time::Instant::now();
    let (out, rounds) = fit(&blob, &pool, &cfg, |r, rep| {
        eprintln!(
            "round {}/{}: {} steps ({} held out), loss {:.3}, accuracy {:.3} (held out {:.3}), {:.0} s",
            r + 1,
            cfg.rounds,
            rep.train_steps,
            rep.held_out_steps,
            rep.loss,
            rep.train_accuracy,
            rep.held_out_accuracy,
            started.elapsed().as_secs_f64()
        );
    })
    .with_context(|| format!("fitting a ground estimator to {}", a.policy.display()))?;
    let fitted = strider::files::policy_of(&a.out, &out)?;
    let macs = strider_runtime::estimator::estimator_macs(&fitted);
    write_atomic(&a.out, &out)?;
    let report = json!({
        "policy": a.policy, "out": a.out, "window": a.window, "hidden": a.hidden,
        "smoothing": a.smoothing,
        "grounds": policy.manifest.grounds.iter().map(|g| g.name).collect::<Vec<_>>(),
        "estimator_macs": macs, "policy_macs": strider_runtime::model::macs(&fitted),
        "blob_bytes": out.len(), "format_version": fitted.format_version(),
        "rounds": rounds, "wall_s": started.elapsed().as_secs_f64(),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let last = rounds.last();
        println!(
            "wrote {} ({} bytes, format version {}): estimator of {} steps, {} MACs per estimate; held-out accuracy {:.3}",
            a.out.display(),
            out.len(),
            fitted.format_version(),
            a.window,
            macs,
            last.map_or(f64::NAN, |r| r.held_out_accuracy)
        );
    }
    Ok(())
}
