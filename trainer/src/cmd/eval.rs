//! `strider eval`: a blob's deterministic returns per task, through the runtime's forward pass.

use anyhow::Result;
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use strider::eval::{evaluate_rows, Rows, EVAL_SEED};
use strider::tasks::load_pool;

/// Options of `eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// The policy blob.
    #[arg(long)]
    policy: PathBuf,
    /// Tasks: `train`, `unseen` or `ROBOT:GROUND[,…]`.
    #[arg(long, default_value = "train")]
    tasks: String,
    /// Episodes per task.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 10)]
    episodes: usize,
    /// Episode seed base.
    #[arg(long, default_value_t = EVAL_SEED)]
    seed: u64,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// Which embedding rows the policy reads: the task's, or the blob's `any` rows (trained
    /// by `[ppo] embed_dropout`) for the robot, the ground or both.
    #[arg(long, value_enum, default_value_t = Rows::Task)]
    rows: Rows,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let bytes = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &bytes)?;
    let pool = load_pool(a.pool.as_deref())?;
    let tasks = strider::tasks::resolve_tasks(&pool, std::slice::from_ref(&a.tasks))?;
    let rows: Vec<serde_json::Value> = evaluate_rows(&policy, &tasks, a.episodes, a.seed, a.rows)?
        .into_iter()
        .map(|e| json!({"task": e.task, "mean_return": e.mean_return, "std_return": e.std_return, "mean_length": e.mean_length, "episodes": e.episodes}))
        .collect();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "{:<24} {:>12} {:>10} {:>10}",
            "task", "mean return", "std", "length"
        );
        for r in &rows {
            println!(
                "{:<24} {:>12.1} {:>10.1} {:>10.1}",
                r["task"].as_str().unwrap_or(""),
                r["mean_return"].as_f64().unwrap_or(f64::NAN),
                r["std_return"].as_f64().unwrap_or(f64::NAN),
                r["mean_length"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
