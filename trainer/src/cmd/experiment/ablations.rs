//! `strider experiment ablations`: training-recipe variants of one method, each trained on
//! the same seeds and evaluated on the same tasks, scored against the specialists
//! ([`strider::score`]) and compared with the baseline variant by paired per-(task, seed)
//! differences with a bootstrap interval. A variant is the base configuration with some
//! keys set (`configs/ablations.toml`); every (variant, seed) is an ordinary training run
//! under `DIR/runs/VARIANT-sSEED`, resumable, so the experiment runs in pieces: `--only`
//! trains some variants (two invocations can share the machine's cores), and
//! `--stop-after-iterations` ends each invocation early.

use super::{eval_run, mean_std, sns_cells, sns_json, train_run, ExperimentArgs, Progress};
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use strider::files::write_atomic;
use strider::score::{paired, Scores, Specialists, TaskReturns};
use strider::select::Export;
use strider::tasks::load_pool;
use strider::train::TrainConfig;

/// Options of `experiment ablations`.
#[derive(Args)]
pub struct AblationArgs {
    #[command(flatten)]
    common: ExperimentArgs,
    /// Train only these variants (comma-separated names); the tables still list every
    /// variant whose runs are finished.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

/// `configs/ablations.toml`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AblationConfig {
    /// The variant every other one is compared with.
    pub baseline: String,
    /// Seeds, the same for every variant.
    pub seeds: Vec<u64>,
    /// Evaluation episodes per task.
    #[serde(default = "ten")]
    pub eval_episodes: usize,
    /// `specialists.json` files covering the evaluated tasks.
    pub specialists: Vec<PathBuf>,
    /// `specialists.json` files of the `unseen` split: when given, every run is also
    /// evaluated zero-shot on `unseen` (robot and ground embeddings never trained together)
    /// and scored against them in a second table.
    #[serde(default)]
    pub unseen_specialists: Vec<PathBuf>,
    /// The configuration a variant starts from (`strider train`'s format; its seed is
    /// replaced by each of `seeds`).
    pub base: TrainConfig,
    /// The variants.
    pub variants: Vec<Variant>,
    /// `--quick` (CI): the step budget of every variant and the seeds.
    #[serde(default)]
    pub quick: Option<AblationQuick>,
}

fn ten() -> usize {
    10
}

/// The `[quick]` overrides of an ablation.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AblationQuick {
    /// Env steps per run.
    pub steps: u64,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Evaluation episodes per task.
    pub eval_episodes: usize,
}

/// One recipe variant.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Run-directory prefix and table row.
    pub name: String,
    /// What it changes, in words.
    #[serde(default)]
    pub about: String,
    /// Another variant whose configuration this one starts from: its `set` (and its own
    /// `extends`, in turn) applies to the base first, then this variant's.
    #[serde(default)]
    pub extends: Option<String>,
    /// Keys set on the base configuration (`{ steps = …, ppo = { … }, net = { … } }`).
    #[serde(default)]
    pub set: toml::Table,
    /// Runs elsewhere to use instead of training, `PREFIX-sSEED` (e.g. the multitask
    /// experiment's `docs/results/multitask/runs/gnn-embedding`), when they hold this
    /// variant's configuration.
    #[serde(default)]
    pub reuse: Option<PathBuf>,
    /// Further variants to compare it with by the same paired differences (its controls:
    /// the configuration it changes, the best one before it).
    #[serde(default)]
    pub compare: Vec<String>,
    /// Which blob of each run is evaluated: `final` or `selected` (the best of the run's
    /// snapshots on its training tasks, scored against `specialists`; it needs `snapshots`
    /// in `set`). A `selected` variant with its `final` twin's configuration and `reuse`
    /// of its runs compares the two on the same training runs.
    #[serde(default, skip_serializing_if = "Export::is_final")]
    pub export: Export,
}

impl Variant {
    /// The run of `reuse` for `seed`, `PREFIX-sSEED`, if the variant names one.
    fn reuse_dir(&self, seed: u64) -> Option<PathBuf> {
        self.reuse
            .as_ref()
            .map(|p| PathBuf::from(format!("{}-s{seed}", p.display())))
    }
}

impl AblationConfig {
    /// Reads `path`, applying `[quick]` when asked; checks the variants.
    fn load(path: &std::path::Path, quick: bool) -> Result<AblationConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut cfg: AblationConfig = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        if quick {
            let q = cfg
                .quick
                .clone()
                .with_context(|| format!("{}: --quick needs a [quick] table", path.display()))?;
            cfg.base.steps = q.steps;
            cfg.seeds = q.seeds;
            cfg.eval_episodes = q.eval_episodes;
            for v in &mut cfg.variants {
                v.set.remove("steps");
                v.reuse = None;
            }
        }
        if cfg.seeds.is_empty() || cfg.eval_episodes == 0 {
            bail!("{}: needs seeds and eval_episodes ≥ 1", path.display());
        }
        let mut names = std::collections::BTreeSet::new();
        for v in &cfg.variants {
            if !names.insert(v.name.as_str()) {
                bail!("{}: variant {:?} is named twice", path.display(), v.name);
            }
            cfg.variant_config(v, 0)
                .with_context(|| format!("{}: variant {:?}", path.display(), v.name))?;
        }
        for v in &cfg.variants {
            if let Some(c) = v.compare.iter().find(|c| !names.contains(c.as_str())) {
                bail!(
                    "{}: variant {:?} compares with {c:?}, which is not a variant",
                    path.display(),
                    v.name
                );
            }
        }
        if !names.contains(cfg.baseline.as_str()) {
            bail!(
                "{}: the baseline {:?} is not a variant",
                path.display(),
                cfg.baseline
            );
        }
        Ok(cfg)
    }

    /// The keys variant `v` sets on the base: those of the variants it extends, then its own.
    fn effective_set(&self, v: &Variant) -> Result<toml::Table> {
        let mut chain = vec![v];
        while let Some(parent) = &chain[chain.len() - 1].extends {
            let p = self
                .variants
                .iter()
                .find(|p| &p.name == parent)
                .with_context(|| format!("extends {parent:?}, which is not a variant"))?;
            if chain.iter().any(|c| c.name == p.name) {
                bail!("extends {parent:?}, which extends it back");
            }
            chain.push(p);
        }
        let mut set = toml::Table::new();
        for c in chain.iter().rev() {
            super::merge_toml(&mut set, &c.set);
        }
        Ok(set)
    }

    /// The training configuration of variant `v` at `seed`. An `[init] policy` path with
    /// `{seed}` in it names each seed's own blob (`runs/recipe-s{seed}/policy.blob`).
    fn variant_config(&self, v: &Variant, seed: u64) -> Result<TrainConfig> {
        let mut table = toml::Table::try_from(&self.base)?;
        super::merge_toml(&mut table, &self.effective_set(v)?);
        let mut tc: TrainConfig = table
            .try_into()
            .map_err(|e| anyhow::anyhow!("{}", e.to_string().trim_end()))?;
        tc.seed = seed;
        if let Some(p) = &tc.init.policy {
            let path = p.to_string_lossy().replace("{seed}", &seed.to_string());
            tc.init.policy = Some(PathBuf::from(path));
        }
        Ok(tc)
    }
}

/// One variant's evaluations: per seed, per task, the mean return.
struct Evaluated {
    variant: Variant,
    steps: u64,
    per_seed: Vec<TaskReturns>,
    /// The same on `unseen` (empty without `unseen_specialists`).
    unseen: Vec<TaskReturns>,
    wall_s: f64,
}

/// Runs `experiment ablations`.
pub fn run(args: AblationArgs) -> Result<()> {
    let a = &args.common;
    let cfg = AblationConfig::load(&a.config, a.quick)?;
    for name in &args.only {
        if !cfg.variants.iter().any(|v| &v.name == name) {
            bail!("--only {name}: no such variant in {}", a.config.display());
        }
    }
    let specialists = Specialists::load(&cfg.specialists)?;
    let unseen_specialists = (!cfg.unseen_specialists.is_empty())
        .then(|| Specialists::load(&cfg.unseen_specialists))
        .transpose()?;
    let pool = load_pool(cfg.base.pool.as_deref())?;
    let split = cfg.base.tasks.join(",");
    std::fs::create_dir_all(a.out.join("runs"))?;
    write_atomic(
        &a.out.join("experiment.toml"),
        toml::to_string(&cfg)?.as_bytes(),
    )?;
    let mut progress = Progress::load(&a.out);
    let chosen: Vec<&Variant> = cfg
        .variants
        .iter()
        .filter(|v| args.only.is_empty() || args.only.contains(&v.name))
        .collect();
    let total = chosen.len() * cfg.seeds.len();
    let mut index = 0;
    for v in &chosen {
        for &seed in &cfg.seeds {
            index += 1;
            let tc = cfg.variant_config(v, seed)?;
            let name = format!("{}-s{seed}", v.name);
            let dir = train_run(
                a,
                &name,
                tc,
                v.reuse_dir(seed),
                (index, total),
                &mut progress,
            )?;
            if !super::finished(&dir) {
                eprintln!(
                    "{name}: stopped before its last iteration; run the same command again to continue"
                );
                return Ok(());
            }
        }
    }
    let mut done = Vec::new();
    'variants: for v in &cfg.variants {
        let eval_cfg = super::ExperimentConfig {
            eval_episodes: cfg.eval_episodes,
            specialists: cfg.specialists.clone(),
            export: v.export,
            ..Default::default()
        };
        let mut per_seed = Vec::new();
        let mut unseen = Vec::new();
        let mut wall_s = 0.0;
        let mut steps = 0;
        for &seed in &cfg.seeds {
            let tc = cfg.variant_config(v, seed)?;
            steps = tc.steps;
            let name = format!("{}-s{seed}", v.name);
            let own = a.out.join("runs").join(&name);
            let reused = v.reuse_dir(seed).filter(|d| super::same_run(d, &tc));
            let dir = reused.unwrap_or(own);
            if !super::same_run(&dir, &tc) || !super::finished(&dir) {
                continue 'variants;
            }
            let ev = eval_run(&dir, &split, &eval_cfg, &pool)?;
            per_seed.push(ev.into_iter().map(|e| (e.task, e.mean_return)).collect());
            if unseen_specialists.is_some() {
                let ev = eval_run(&dir, "unseen", &eval_cfg, &pool)?;
                unseen.push(ev.into_iter().map(|e| (e.task, e.mean_return)).collect());
            }
            wall_s += run_wall_s(&progress, &name, &dir);
        }
        done.push(Evaluated {
            variant: v.clone(),
            steps,
            per_seed,
            unseen,
            wall_s,
        });
    }
    write_tables(
        a,
        &cfg,
        &split,
        &done,
        (&specialists, unseen_specialists.as_ref()),
    )
}

/// The mean and std over seeds of the per-seed mean return over tasks.
fn mean_return(per_seed: &[TaskReturns]) -> (f64, f64) {
    let means: Vec<f64> = per_seed
        .iter()
        .map(|r| r.iter().map(|t| t.1).sum::<f64>() / r.len().max(1) as f64)
        .collect();
    mean_std(&means)
}

/// The paired difference of `s` (variant `e`'s scores) against the baseline's, and its
/// table cell (`—` for the baseline itself).
fn versus_baseline(
    cfg: &AblationConfig,
    e: &Evaluated,
    s: &Scores,
    base: Option<&Scores>,
) -> Result<(Option<strider::score::Paired>, String)> {
    let diff = match base {
        Some(b) if e.variant.name != cfg.baseline => Some(paired(s, b)?),
        _ => None,
    };
    let cell = diff.as_ref().map_or("—".to_string(), |d| {
        format!("{:+.3} [{:+.3}, {:+.3}]", d.mean_diff, d.ci95[0], d.ci95[1])
    });
    Ok((diff, cell))
}

/// Each variant's `compare` list as paired differences of its scores: the markdown lines,
/// and per variant its JSON entries.
fn compared(
    done: &[Evaluated],
    scores: &[Scores],
) -> Result<(Vec<String>, Vec<Vec<serde_json::Value>>)> {
    let mut lines = Vec::new();
    let mut per_variant = Vec::new();
    for (e, s) in done.iter().zip(scores) {
        let mut versus = Vec::new();
        for other in &e.variant.compare {
            let Some(k) = done.iter().position(|x| &x.variant.name == other) else {
                continue;
            };
            let d = paired(s, &scores[k])?;
            lines.push(format!(
                "- `{}` − `{other}`: {:+.3} [{:+.3}, {:+.3}]\n",
                e.variant.name, d.mean_diff, d.ci95[0], d.ci95[1]
            ));
            versus.push(json!({"variant": other, "mean_diff": d.mean_diff, "ci95": d.ci95, "per_task": d.per_task}));
        }
        per_variant.push(versus);
    }
    Ok((lines, per_variant))
}

/// The zero-shot table (markdown) and, per finished variant, its scores on `unseen`
/// against `specialists`, with the paired difference against the baseline and the ratio to
/// its own training-task `sns_mean`.
fn zero_shot(
    cfg: &AblationConfig,
    done: &[Evaluated],
    train: &[Scores],
    specialists: &Specialists,
) -> Result<(String, Vec<Option<serde_json::Value>>)> {
    let scores: Vec<Scores> = done
        .iter()
        .map(|e| Scores::new(&e.unseen, specialists))
        .collect::<Result<_>>()?;
    let base = done
        .iter()
        .position(|e| e.variant.name == cfg.baseline)
        .map(|k| &scores[k]);
    let mut md = format!(
        "\nZero-shot on `unseen` (each robot on the grounds it was not trained on; s against the \
         unseen split's specialists; the same episodes and bootstrap; Δ against `{}`; ratio: \
         unseen sns_mean / training-task sns_mean):\n\n\
         | variant | mean return | sns_mean | sns_iqm [95 % CI] | sns_worst | sns_coverage_80 | Δ sns vs baseline [95 % CI] | ratio |\n\
         |---|---|---|---|---|---|---|---|\n",
        cfg.baseline
    );
    let (lines, versus) = compared(done, &scores)?;
    let mut out = Vec::new();
    for (((e, s), t), vs) in done.iter().zip(&scores).zip(train).zip(versus) {
        let (rm, rs) = mean_return(&e.unseen);
        let (diff, diff_cell) = versus_baseline(cfg, e, s, base)?;
        let (sum, own) = (s.summary(), t.summary());
        let ratio = sum.sns_mean.mean / own.sns_mean.mean;
        md.push_str(&format!(
            "| {} | {rm:.1} ± {rs:.1} | {} | {diff_cell} | {ratio:.2} |\n",
            e.variant.name,
            sns_cells(&sum),
        ));
        out.push(Some(json!({
            "mean_return": {"mean": rm, "std": rs},
            "sns": sns_json(s),
            "vs_baseline": diff,
            "vs": vs,
            "ratio_to_train": ratio,
        })));
    }
    if !lines.is_empty() {
        md.push_str(
            "\nFurther paired differences on `unseen` (`compare`), the same bootstrap:\n\n",
        );
        lines.iter().for_each(|c| md.push_str(c));
    }
    Ok((md, out))
}

/// A run's training seconds: from this experiment's progress, or for a reused run from the
/// progress of the experiment it belongs to (`DIR/runs/NAME` → `DIR/progress.json`), or
/// for a run trained by `strider train` itself from its metrics (`wall_s` counts every
/// invocation of a resumed run).
fn run_wall_s(progress: &Progress, name: &str, dir: &std::path::Path) -> f64 {
    if let Some(&s) = progress.wall_s.get(name) {
        return s;
    }
    let own = dir.file_name().and_then(|n| n.to_str()).unwrap_or("");
    dir.parent()
        .and_then(|runs| runs.parent())
        .map(Progress::load)
        .and_then(|p| p.wall_s.get(own).copied())
        .or_else(|| {
            let c = strider::plot::read_run_metrics(dir).ok()?;
            c.wall_s.iter().rev().copied().find(|w| w.is_finite())
        })
        .unwrap_or(0.0)
}

/// `ablations.md` and `ablations.json` from the finished variants.
fn write_tables(
    a: &ExperimentArgs,
    cfg: &AblationConfig,
    split: &str,
    done: &[Evaluated],
    (specialists, unseen_specialists): (&Specialists, Option<&Specialists>),
) -> Result<()> {
    let scores: Vec<Scores> = done
        .iter()
        .map(|e| Scores::new(&e.per_seed, specialists))
        .collect::<Result<_>>()?;
    let base = done
        .iter()
        .position(|e| e.variant.name == cfg.baseline)
        .map(|k| &scores[k]);
    let mut md = format!(
        "# Recipe ablations of {}\n\nEvery variant trained with seeds {:?} on `{split}`, its final blob \
         evaluated with the runtime's deterministic forward pass, {} episodes per task; s = return / \
         specialist's return per task. Δ: the paired difference of min(s, 1.2) against `{}` over \
         (task, seed), with a two-level bootstrap 95 % interval.\n\n\
         | variant | env steps | mean return | sns_mean | sns_iqm [95 % CI] | sns_worst | sns_coverage_80 | Δ sns vs baseline [95 % CI] | train s |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        cfg.base.method.name(),
        cfg.seeds,
        cfg.eval_episodes,
        cfg.baseline
    );
    let unseen = match unseen_specialists {
        Some(sp) => zero_shot(cfg, done, &scores, sp)?,
        None => (String::new(), done.iter().map(|_| None).collect()),
    };
    let (unseen_md, unseen) = unseen;
    let (compare_lines, versus) = compared(done, &scores)?;
    let mut rows = Vec::new();
    for (((e, s), zero_shot), versus) in done.iter().zip(&scores).zip(&unseen).zip(versus) {
        let (rm, rs) = mean_return(&e.per_seed);
        let (diff, diff_cell) = versus_baseline(cfg, e, s, base)?;
        md.push_str(&format!(
            "| {} | {} | {rm:.1} ± {rs:.1} | {} | {diff_cell} | {:.0} |\n",
            e.variant.name,
            e.steps,
            sns_cells(&s.summary()),
            e.wall_s
        ));
        let mut row = json!({
            "variant": e.variant.name,
            "about": e.variant.about,
            "set": cfg.effective_set(&e.variant)?,
            "env_steps": e.steps,
            "mean_return": {"mean": rm, "std": rs},
            "sns": sns_json(s),
            "vs_baseline": diff,
            "vs": versus,
            "train_wall_s": e.wall_s,
            "seeds": e.per_seed.iter().zip(&cfg.seeds).map(|(r, seed)| json!({
                "seed": seed,
                "tasks": r.iter().map(|(t, v)| json!({"task": t, "mean_return": v})).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        });
        if let Some(u) = zero_shot {
            row["unseen"] = u.clone();
        }
        rows.push(row);
    }
    let pending: Vec<&str> = cfg
        .variants
        .iter()
        .filter(|v| !done.iter().any(|e| e.variant.name == v.name))
        .map(|v| v.name.as_str())
        .collect();
    if !compare_lines.is_empty() {
        md.push_str(
            "\nFurther paired differences of min(s, 1.2) (`compare`), the same bootstrap:\n\n",
        );
        compare_lines.iter().for_each(|c| md.push_str(c));
    }
    md.push_str(&unseen_md);
    md.push('\n');
    for v in &cfg.variants {
        md.push_str(&format!("- `{}`: {}\n", v.name, v.about));
    }
    if !pending.is_empty() {
        md.push_str(&format!("\nNot finished yet: {}.\n", pending.join(", ")));
    }
    let out = json!({
        "meta": {
            "method": cfg.base.method.name(),
            "baseline": cfg.baseline,
            "seeds": cfg.seeds,
            "tasks": split,
            "eval_episodes": cfg.eval_episodes,
            "eval_seed": strider::eval::EVAL_SEED,
            "quick": a.quick,
            "pending": pending,
        },
        "variants": rows,
    });
    write_atomic(
        &a.out.join("ablations.json"),
        &serde_json::to_vec_pretty(&out)?,
    )?;
    write_atomic(&a.out.join("ablations.md"), md.as_bytes())?;
    print!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(variants: &str) -> AblationConfig {
        let text = format!(
            "baseline = \"a\"\nseeds = [1]\nspecialists = []\n[base]\nmethod = \"gnn-embedding\"\n{variants}"
        );
        toml::from_str(&text).expect("config")
    }

    #[test]
    fn a_variant_starts_from_the_one_it_extends() {
        let cfg = config(
            "[[variants]]\nname = \"a\"\nset = { steps = 7, ppo = { num_envs = 3, num_steps = 5 } }\n\
             [[variants]]\nname = \"b\"\nextends = \"a\"\nset = { ppo = { num_steps = 9 } }\n",
        );
        let b = cfg.variant_config(&cfg.variants[1], 4).expect("b");
        assert_eq!((b.steps, b.seed), (7, 4));
        assert_eq!((b.ppo.num_envs, b.ppo.num_steps), (3, 9));
    }

    #[test]
    fn an_init_policy_names_each_seeds_blob() {
        let cfg = config(
            "[[variants]]\nname = \"a\"\nset = { init = { policy = \"runs/r-s{seed}/p.blob\" } }\n\
             [[variants]]\nname = \"b\"\nset = { init = { policy = \"one.blob\" } }\n",
        );
        let a = cfg.variant_config(&cfg.variants[0], 3).expect("a");
        assert_eq!(a.init.policy, Some(PathBuf::from("runs/r-s3/p.blob")));
        let b = cfg.variant_config(&cfg.variants[1], 3).expect("b");
        assert_eq!(b.init.policy, Some(PathBuf::from("one.blob")));
    }

    #[test]
    fn an_unknown_or_circular_parent_is_refused() {
        let cfg = config("[[variants]]\nname = \"a\"\nextends = \"z\"\n");
        let err = cfg.variant_config(&cfg.variants[0], 1).unwrap_err();
        assert!(err.to_string().contains("not a variant"), "{err}");
        let cfg = config(
            "[[variants]]\nname = \"a\"\nextends = \"b\"\n[[variants]]\nname = \"b\"\nextends = \"a\"\n",
        );
        let err = cfg.variant_config(&cfg.variants[0], 1).unwrap_err();
        assert!(err.to_string().contains("extends it back"), "{err}");
    }
}
