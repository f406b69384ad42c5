//! `strider experiment morphology`: one GNN-embedding policy across several skeletons
//! against one policy per skeleton at the same total budget. Per seed, the *mixed* run
//! trains one set of weights on every skeleton's training tasks at once (the mixed pool,
//! each skeleton's `steps` and worlds, summed); each *separate* run trains the same
//! configuration on one skeleton's pool alone. Every final blob is evaluated with the
//! runtime's deterministic forward pass on each skeleton's training and unseen tasks and
//! scored against that skeleton's specialists ([`strider::score`]); mixed and separate are
//! compared by paired per-(task, seed) differences. Runs live under `DIR/runs/` (`mixed-sN`,
//! `SKELETON-sN`), resumable like every experiment's; `--only` trains some of them.

use super::{eval_run, mean_std, sns_cells, sns_json, train_run, ExperimentArgs, Progress};
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::{Path, PathBuf};
use strider::files::write_atomic;
use strider::score::{paired, Scores, Specialists, TaskReturns};
use strider::tasks::{load_pool, resolve_tasks};
use strider::train::TrainConfig;

/// Options of `experiment morphology`.
#[derive(Args)]
pub struct MorphologyArgs {
    #[command(flatten)]
    common: ExperimentArgs,
    /// Train only these runs' kinds (comma-separated: `mixed` and skeleton names); the
    /// tables still list whatever is finished.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

/// `configs/morphology.toml`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MorphologyConfig {
    /// Seeds, the same for every run.
    pub seeds: Vec<u64>,
    /// Evaluation episodes per task.
    pub eval_episodes: usize,
    /// The pool of every skeleton's robots (its splits the union of theirs).
    pub mixed_pool: PathBuf,
    /// One skeleton's run (`strider train`'s format; its pool and seed are replaced). The
    /// mixed run takes `steps` and `ppo.num_envs` times the number of skeletons.
    pub base: TrainConfig,
    /// The skeletons.
    pub skeletons: Vec<SkeletonEntry>,
    /// `--quick` (CI): fewer steps, seeds and episodes.
    pub quick: Option<super::QuickConfig>,
}

/// One skeleton of the experiment.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkeletonEntry {
    /// Its name (`hopper`, …): the run prefix and table row.
    pub name: String,
    /// Its own pool (default: the shipped Hopper pool).
    #[serde(default)]
    pub pool: Option<PathBuf>,
    /// `specialists.json` of its training split.
    pub specialists: Vec<PathBuf>,
    /// `specialists.json` of its unseen split (scores zero-shot; without them the unseen
    /// tasks get returns only).
    #[serde(default)]
    pub unseen_specialists: Vec<PathBuf>,
}

impl MorphologyConfig {
    fn load(path: &Path, quick: bool) -> Result<MorphologyConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut cfg: MorphologyConfig = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        if quick {
            let q = cfg
                .quick
                .clone()
                .with_context(|| format!("{}: --quick needs a [quick] table", path.display()))?;
            cfg.base.steps = q.steps;
            cfg.seeds = q.seeds;
            cfg.eval_episodes = q.eval_episodes;
        }
        if cfg.seeds.is_empty() || cfg.eval_episodes == 0 || cfg.skeletons.len() < 2 {
            bail!(
                "{}: needs seeds, eval_episodes ≥ 1 and two skeletons or more",
                path.display()
            );
        }
        Ok(cfg)
    }

    /// The mixed run's configuration at `seed`.
    fn mixed(&self, seed: u64) -> TrainConfig {
        let n = self.skeletons.len();
        let mut tc = self.base.clone();
        tc.pool = Some(self.mixed_pool.clone());
        tc.steps *= n as u64;
        tc.ppo.num_envs *= n;
        tc.seed = seed;
        tc
    }

    /// Skeleton `k`'s separate run at `seed`.
    fn separate(&self, k: usize, seed: u64) -> TrainConfig {
        let mut tc = self.base.clone();
        tc.pool = self.skeletons[k].pool.clone();
        tc.seed = seed;
        // One skeleton: how several would update changes nothing. The default keeps the
        // separate runs of configurations that differ only there the same runs.
        tc.ppo.skeleton_update = strider::ppo::SkeletonUpdate::default();
        tc
    }

    /// Every run: (kind, name, configuration).
    fn runs(&self) -> Vec<(String, String, TrainConfig)> {
        let mut v = Vec::new();
        for &seed in &self.seeds {
            v.push(("mixed".into(), format!("mixed-s{seed}"), self.mixed(seed)));
            for (k, s) in self.skeletons.iter().enumerate() {
                let name = format!("{}-s{seed}", s.name);
                v.push((s.name.clone(), name, self.separate(k, seed)));
            }
        }
        v
    }
}

/// Runs `experiment morphology`.
pub fn run(args: MorphologyArgs) -> Result<()> {
    let a = &args.common;
    let cfg = MorphologyConfig::load(&a.config, a.quick)?;
    for kind in &args.only {
        if kind != "mixed" && !cfg.skeletons.iter().any(|s| &s.name == kind) {
            bail!(
                "--only {kind}: neither `mixed` nor a skeleton of {}",
                a.config.display()
            );
        }
    }
    std::fs::create_dir_all(a.out.join("runs"))?;
    write_atomic(
        &a.out.join("experiment.toml"),
        toml::to_string(&cfg)?.as_bytes(),
    )?;
    let mut progress = Progress::load(&a.out);
    let chosen: Vec<_> = cfg
        .runs()
        .into_iter()
        .filter(|(kind, _, _)| args.only.is_empty() || args.only.contains(kind))
        .collect();
    for (i, (_, name, tc)) in chosen.iter().enumerate() {
        let reuse = super::reusable_run(a, name, tc);
        let dir = train_run(
            a,
            name,
            tc.clone(),
            reuse,
            (i + 1, chosen.len()),
            &mut progress,
        )?;
        if !super::finished(&dir) {
            eprintln!(
                "{name}: stopped before its last iteration; run the same command again to continue"
            );
            return Ok(());
        }
    }
    let all_done = cfg.runs().iter().all(|(_, name, tc)| {
        let dir = run_dir(a, name, tc);
        super::same_run(&dir, tc) && super::finished(&dir)
    });
    if !all_done {
        eprintln!("not every run is finished yet: the tables wait for them");
        return Ok(());
    }
    write_tables(a, &cfg, &progress)
}

/// Where run `name` of configuration `tc` lives: the finished run of `--runs-from` when it
/// holds the same configuration, else under `DIR/runs/`.
fn run_dir(a: &ExperimentArgs, name: &str, tc: &TrainConfig) -> PathBuf {
    super::reusable_run(a, name, tc).unwrap_or_else(|| a.out.join("runs").join(name))
}

/// A run's `[(task, return)]` on `split`, in the order of `names`.
fn evaluations(
    dir: &Path,
    cfg: &MorphologyConfig,
    pool: &strider_sim::family::Pool,
    split: &str,
    names: &[String],
) -> Result<TaskReturns> {
    let eval_cfg = super::ExperimentConfig {
        eval_episodes: cfg.eval_episodes,
        ..Default::default()
    };
    let ev = eval_run(dir, split, &eval_cfg, pool)?;
    names
        .iter()
        .map(|n| {
            ev.iter()
                .find(|e| &e.task == n)
                .map(|e| (n.clone(), e.mean_return))
                .with_context(|| format!("{}: no evaluation of {n}", dir.display()))
        })
        .collect()
}

/// The mean and std over seeds of the per-seed mean return.
fn mean_return(per_seed: &[TaskReturns]) -> serde_json::Value {
    let means: Vec<f64> = per_seed
        .iter()
        .map(|r| r.iter().map(|t| t.1).sum::<f64>() / r.len().max(1) as f64)
        .collect();
    let (m, s) = mean_std(&means);
    json!({"mean": m, "std": s})
}

/// One policy's entry on one split: its mean return and, with specialists, its score.
fn entry(
    per_seed: &[TaskReturns],
    specialists: Option<&Specialists>,
) -> Result<(serde_json::Value, Option<Scores>)> {
    let mut v = json!({"mean_return": mean_return(per_seed)});
    let scores = specialists
        .map(|sp| Scores::new(per_seed, sp))
        .transpose()?;
    if let Some(s) = &scores {
        super::merge_json(&mut v, sns_json(s));
    }
    Ok((v, scores))
}

/// `table.md` and `table.json` from the finished runs.
fn write_tables(a: &ExperimentArgs, cfg: &MorphologyConfig, progress: &Progress) -> Result<()> {
    let mixed_pool = load_pool(Some(&cfg.mixed_pool))?;
    let n = cfg.skeletons.len();
    let mut md = format!(
        "# One GNN-embedding policy across {n} skeletons\n\n\
         Per seed ({:?}): *mixed*, one policy trained on every skeleton's training tasks at once \
         ({} env steps, {} worlds × {} steps per iteration); *separate*, the same configuration \
         on one skeleton's pool alone ({} env steps, {} worlds each). Every final blob evaluated \
         with the runtime's deterministic forward pass, {} episodes per task; s = return / the \
         task's specialist's return; Δ: mixed − separate of min(s, 1.2) over (task, seed), \
         two-level bootstrap 95 % interval. *unseen*: zero-shot on the skeleton's unseen split.\n\n\
         | skeleton | policy | split | mean return | sns_mean | sns_iqm [95 % CI] | sns_worst (task) | sns_coverage_80 |\n\
         |---|---|---|---|---|---|---|---|\n",
        cfg.seeds,
        cfg.mixed(0).steps,
        cfg.mixed(0).ppo.num_envs,
        cfg.base.ppo.num_steps,
        cfg.base.steps,
        cfg.base.ppo.num_envs,
        cfg.eval_episodes,
    );
    let mut deltas = String::from(
        "\nMixed − separate, paired:\n\n| skeleton | split | Δ sns [95 % CI] |\n|---|---|---|\n",
    );
    let mut rows = Vec::new();
    for (k, sk) in cfg.skeletons.iter().enumerate() {
        let pool = load_pool(sk.pool.as_deref())?;
        let mut row = json!({"skeleton": sk.name});
        for split in ["train", "unseen"] {
            let names: Vec<String> = resolve_tasks(&pool, &[split.to_string()])?
                .into_iter()
                .map(|t| t.name)
                .collect();
            let files = if split == "train" {
                &sk.specialists
            } else {
                &sk.unseen_specialists
            };
            let specialists = (!files.is_empty() && files.iter().all(|f| f.exists()))
                .then(|| Specialists::load(files))
                .transpose()?;
            let mut mixed = Vec::new();
            let mut separate = Vec::new();
            for &seed in &cfg.seeds {
                let dir = run_dir(a, &format!("mixed-s{seed}"), &cfg.mixed(seed));
                mixed.push(evaluations(&dir, cfg, &mixed_pool, split, &names)?);
                let name = format!("{}-s{seed}", sk.name);
                separate.push(evaluations(
                    &run_dir(a, &name, &cfg.separate(k, seed)),
                    cfg,
                    &pool,
                    split,
                    &names,
                )?);
            }
            let (mut mv, ms) = entry(&mixed, specialists.as_ref())?;
            let (sv, ss) = entry(&separate, specialists.as_ref())?;
            for (policy, s, per_seed) in [("mixed", &ms, &mixed), ("separate", &ss, &separate)] {
                let r = mean_return(per_seed);
                let cells = s.as_ref().map_or("— | — | — | —".to_string(), |s| {
                    sns_cells(&s.summary())
                });
                md.push_str(&format!(
                    "| {} | {policy} | {split} | {:.1} ± {:.1} | {cells} |\n",
                    sk.name,
                    r["mean"].as_f64().unwrap_or(f64::NAN),
                    r["std"].as_f64().unwrap_or(f64::NAN),
                ));
            }
            let diff = match (&ms, &ss) {
                (Some(m), Some(s)) => Some(paired(m, s)?),
                _ => None,
            };
            if let Some(d) = &diff {
                deltas.push_str(&format!(
                    "| {} | {split} | {:+.3} [{:+.3}, {:+.3}] |\n",
                    sk.name, d.mean_diff, d.ci95[0], d.ci95[1]
                ));
            }
            let diff = diff.map(|d| json!({"mean_diff": d.mean_diff, "ci95": d.ci95}));
            if split == "train" {
                row["mixed"] = mv;
                row["separate"] = sv;
                row["mixed_minus_separate"] = json!(diff);
            } else {
                // The mixed policy's zero-shot score, with the separate one's beside it.
                mv["separate"] = sv;
                mv["mixed_minus_separate"] = json!(diff);
                row["unseen"] = mv;
            }
        }
        rows.push(row);
    }
    md.push_str(&deltas);
    let wall: serde_json::Map<String, serde_json::Value> = progress
        .wall_s
        .iter()
        .map(|(k, v)| (k.clone(), json!(v)))
        .collect();
    md.push_str(&format!(
        "\nTraining wall time, all runs: {:.0} s.\n",
        progress.total_s()
    ));
    let table = json!({
        "seeds": cfg.seeds,
        "eval_episodes": cfg.eval_episodes,
        "mixed_env_steps": cfg.mixed(0).steps,
        "separate_env_steps": cfg.base.steps,
        "skeletons": rows,
        "train_wall_s": wall,
    });
    write_atomic(&a.out.join("table.md"), md.as_bytes())?;
    write_atomic(
        &a.out.join("table.json"),
        &serde_json::to_vec_pretty(&table)?,
    )?;
    eprintln!("wrote {} and table.json", a.out.join("table.md").display());
    Ok(())
}
