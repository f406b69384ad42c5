//! `strider experiment specialists`: one single-task PPO run per task and seed (CleanRL's
//! settings and 64 × 64 net, `configs/specialists.toml`), each evaluated exactly as the
//! multitask policies are (the runtime's deterministic forward pass, the same episode
//! seeds), into `DIR/specialists.md` and `DIR/specialists.json`: what a user would reach by
//! training one policy per robot and ground. Resumable like the other experiments: every
//! run is an ordinary training run under `DIR/runs/`, its evaluation cached beside it.

use super::{eval_run, load, mean_std, pm, train_run, ExperimentArgs, Progress};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use serde_json::json;
use std::path::Path;
use strider::files::write_atomic;
use strider::tasks::{load_pool, resolve_tasks};
use strider::train::TrainConfig;

/// Which tasks get a specialist.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Split {
    /// The training split.
    Train,
    /// The unseen split.
    Unseen,
    /// Both.
    All,
}

/// Options of `experiment specialists`.
#[derive(Args)]
pub struct SpecialistsArgs {
    #[command(flatten)]
    common: ExperimentArgs,
    /// The tasks.
    #[arg(long, value_enum, default_value = "all")]
    split: Split,
    /// These tasks instead of a split (`ROBOT:GROUND,…`, as `strider train --tasks`); each
    /// row's `split` says whether the task is in the pool's training or unseen split or in
    /// neither (`other`).
    #[arg(long, conflicts_with = "split")]
    tasks: Option<String>,
}

/// One task's specialists: per seed its evaluation (mean return, its spread, mean length)
/// and its run directory relative to the output directory.
struct TaskRow {
    task: String,
    split: &'static str,
    seeds: Vec<(u64, f64, f64, f64, String)>,
}

/// Runs `experiment specialists`.
pub fn run(args: SpecialistsArgs) -> Result<()> {
    let a = &args.common;
    let cfg = load(a)?;
    if cfg.methods.len() != 1 {
        bail!(
            "{}: a specialist is one method (methods = [\"mlp\"])",
            a.config.display()
        );
    }
    let pool = load_pool(cfg.pool.as_deref())?;
    let splits: &[&'static str] = match args.split {
        Split::Train => &["train"],
        Split::Unseen => &["unseen"],
        Split::All => &["train", "unseen"],
    };
    let mut todo = Vec::new();
    if let Some(list) = &args.tasks {
        let names = |split: &str| -> Result<Vec<String>> {
            let tasks = resolve_tasks(&pool, &[split.to_string()])?;
            Ok(tasks.into_iter().map(|t| t.name).collect())
        };
        let (train, unseen) = (names("train")?, names("unseen")?);
        for task in resolve_tasks(&pool, std::slice::from_ref(list))? {
            let split = match (train.contains(&task.name), unseen.contains(&task.name)) {
                (true, _) => "train",
                (_, true) => "unseen",
                _ => "other",
            };
            todo.push((split, task.name));
        }
    } else {
        for &split in splits {
            for task in resolve_tasks(&pool, &[split.to_string()])? {
                todo.push((split, task.name));
            }
        }
    }
    std::fs::create_dir_all(&a.out)?;
    write_atomic(
        &a.out.join("experiment.toml"),
        toml::to_string(&cfg)?.as_bytes(),
    )?;
    let mut progress = Progress::load(&a.out);
    let total = todo.len() * cfg.seeds.len();
    let mut rows = Vec::new();
    for (k, (split, task)) in todo.iter().enumerate() {
        let mut row = TaskRow {
            task: task.clone(),
            split,
            seeds: Vec::new(),
        };
        for (s, &seed) in cfg.seeds.iter().enumerate() {
            let tc = TrainConfig {
                method: cfg.methods[0],
                steps: cfg.steps,
                seed,
                tasks: vec![task.clone()],
                snapshots: 0,
                pool: cfg.pool.clone(),
                net: cfg.net.clone(),
                ppo: cfg.ppo.clone(),
                distill: Default::default(),
                init: cfg.init.clone(),
            };
            let name = strider::distill::specialist_run_name(task, seed);
            let index = k * cfg.seeds.len() + s + 1;
            let reuse = super::reusable_run(a, &name, &tc);
            let dir = train_run(a, &name, tc, reuse, (index, total), &mut progress)?;
            if !super::finished(&dir) {
                bail!("{name} stopped before its last iteration (--stop-after-iterations); run the same command again to continue");
            }
            let e = eval_run(&dir, task, &cfg, &pool)?;
            let e = e
                .first()
                .ok_or_else(|| anyhow::anyhow!("{task}: no evaluation"))?;
            let run = relative_to(&dir, &a.out)?;
            row.seeds
                .push((seed, e.mean_return, e.std_return, e.mean_length, run));
        }
        rows.push(row);
    }
    write_tables(a, &cfg, &rows, progress.total_s())
}

/// `specialists.json` and `specialists.md` from the evaluations.
fn write_tables(
    a: &ExperimentArgs,
    cfg: &super::ExperimentConfig,
    rows: &[TaskRow],
    wall_s: f64,
) -> Result<()> {
    let mut md = format!(
        "# Specialists: one {} policy per task\n\n{} env steps per task and seed, seeds {:?}; \
         evaluated with the runtime's deterministic forward pass, {} episodes per task seeded \
         {} + k. Mean over seeds of each seed's mean return (± the std over seeds). Training \
         wall time: {:.0} s.\n\n| task | split | return | episode length | per seed |\n|---|---|---|---|---|\n",
        cfg.methods[0].name(),
        cfg.steps,
        cfg.seeds,
        cfg.eval_episodes,
        strider::eval::EVAL_SEED,
        wall_s
    );
    let mut json_rows = Vec::new();
    for r in rows {
        let rets: Vec<f64> = r.seeds.iter().map(|s| s.1).collect();
        let lens: Vec<f64> = r.seeds.iter().map(|s| s.3).collect();
        let (rm, rs) = mean_std(&rets);
        let (lm, ls) = mean_std(&lens);
        let per_seed: Vec<String> = rets.iter().map(|v| format!("{v:.1}")).collect();
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            r.task,
            r.split,
            pm(rm, rs, 1),
            pm(lm, ls, 1),
            per_seed.join(" / ")
        ));
        json_rows.push(json!({
            "task": r.task,
            "split": r.split,
            "mean_return": {"mean": rm, "std": rs},
            "mean_length": {"mean": lm, "std": ls},
            "seeds": r.seeds.iter().map(|(seed, ret, std, len, run)| json!({
                "seed": seed, "mean_return": ret, "std_return": std, "mean_length": len,
                "run": run
            })).collect::<Vec<_>>(),
        }));
    }
    let out = json!({
        "meta": {
            "method": cfg.methods[0].name(),
            "steps_per_task_and_seed": cfg.steps,
            "seeds": cfg.seeds,
            "eval_episodes": cfg.eval_episodes,
            "eval_seed": strider::eval::EVAL_SEED,
            "quick": a.quick,
            "training_wall_s": wall_s,
        },
        "tasks": json_rows,
    });
    write_atomic(
        &a.out.join("specialists.json"),
        &serde_json::to_vec_pretty(&out)?,
    )?;
    write_atomic(&a.out.join("specialists.md"), md.as_bytes())?;
    print!("{md}");
    Ok(())
}

/// `path` relative to the directory `base` (both must exist), `/`-separated: where a
/// reused run lies seen from the output directory, so that the table stays valid wherever
/// the repository is checked out.
fn relative_to(path: &Path, base: &Path) -> Result<String> {
    let canon = |p: &Path| {
        p.canonicalize()
            .with_context(|| format!("cannot resolve {}", p.display()))
    };
    let (path, base) = (canon(path)?, canon(base)?);
    let (p, b): (Vec<_>, Vec<_>) = (path.components().collect(), base.components().collect());
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut parts: Vec<String> = vec!["..".into(); b.len() - common];
    parts.extend(
        p[common..]
            .iter()
            .map(|c| c.as_os_str().to_string_lossy().into_owned()),
    );
    Ok(parts.join("/"))
}
