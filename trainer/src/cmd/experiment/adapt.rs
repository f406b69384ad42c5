//! `experiment adapt`: few-shot adaptation to robots outside the family. Each robot of a
//! family file is adapted from a multitask blob (`strider adapt`, one run per seed, each
//! seed starting from its own blob) and the same network is trained from scratch on the
//! same tasks with the same budget; both are evaluated at the same env-step counts and
//! measured against the robot's specialists. What adaptation costs the pool's robots is
//! measured too (it is nothing when only the new embedding row learns).
//!
//! Per robot it writes `DIR/ROBOT/adapt.json` and `DIR/ROBOT/curves.png`; `DIR/adapt.md`
//! and `DIR/adapt.png` hold every robot. Each run is cached in `DIR/ROBOT/runs/` (its JSON
//! and its adapted blob) under a key of everything that decides it, so running again
//! continues where it stopped.

use super::mean_std;
use crate::cmd::adapt::{adapt, AdaptArgs, Algorithm, Learn, Mark, StartRow, SEARCH_HORIZON};
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::{Path, PathBuf};
use strider::eval::{evaluate, EVAL_SEED};
use strider::files::{policy_of, read_blob, write_atomic};
use strider::plot::{write_panels, Line};
use strider::score::Specialists;
use strider::tasks::{load_pool, resolve_tasks};
use strider::td3::Td3Config;

/// Options of `experiment adapt`.
#[derive(Args)]
pub struct AdaptExperimentArgs {
    /// The experiment's configuration (TOML; see configs/out-of-family/adapt.toml).
    #[arg(long)]
    config: PathBuf,
    /// Output directory; running again continues what is there.
    #[arg(long)]
    out: PathBuf,
    /// The config's `[quick]` section (for CI: seconds, not hours).
    #[arg(long)]
    quick: bool,
    /// Run only these robots (comma-separated); the tables still list every robot whose
    /// runs are all cached. Two invocations with disjoint lists share a machine.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

fn default_search_horizon() -> usize {
    SEARCH_HORIZON
}

fn is_default_search_horizon(h: &usize) -> bool {
    *h == SEARCH_HORIZON
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// What `adapt.md` says of the KL-adaptive rate, the pull toward the blob and a separate
/// critic, if set.
fn rate_rules(cfg: &AdaptConfig) -> String {
    let mut s = String::new();
    if cfg.kl_target > 0.0 {
        s += &format!(", the rate KL-adaptive to {}", cfg.kl_target);
    }
    if cfg.target_kl > 0.0 {
        s += &format!(
            ", each update's epochs stopped once the KL passes {}",
            cfg.target_kl
        );
    }
    if cfg.anchor > 0.0 {
        s += &format!(
            ", the weights pulled {} of the way back to the blob's after each iteration",
            cfg.anchor
        );
    }
    if !cfg.critic.is_empty() && cfg.algorithm == Algorithm::Ppo {
        let widths: Vec<String> = cfg.critic.iter().map(usize::to_string).collect();
        s += &format!(", a separate {} MLP critic", widths.join(" × "));
    }
    if cfg.algorithm == Algorithm::Td3 {
        let widths: Vec<String> = if cfg.critic.is_empty() {
            Td3Config::default().critic_widths
        } else {
            cfg.critic.clone()
        }
        .iter()
        .map(usize::to_string)
        .collect();
        s += &format!(
            "; TD3 off-policy, from scratch too: twin {} MLP critics, exploration σ {}",
            widths.join(" × "),
            cfg.init_std
        );
        if cfg.bc_alpha > 0.0 {
            s += &format!(", TD3+BC α {}", cfg.bc_alpha);
        }
    }
    s
}

/// `configs/out-of-family/adapt.toml`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptConfig {
    /// The robot family file of the new robots.
    pub robots: PathBuf,
    /// Which of its robots to adapt to.
    pub names: Vec<String>,
    /// The multitask blob each seed starts from (one per seed, in order).
    pub policies: Vec<PathBuf>,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// The new robots' `specialists.json`.
    pub specialists: PathBuf,
    /// Env-step budget per run.
    pub steps: u64,
    /// Evaluations after these many env steps (the start and the end are always evaluated).
    pub eval_at: Vec<u64>,
    /// Evaluation episodes per ground.
    pub eval_episodes: usize,
    /// `strider adapt --algorithm` (left out of the cache key when `ppo`).
    #[serde(default, skip_serializing_if = "Algorithm::is_ppo")]
    pub algorithm: Algorithm,
    /// `strider adapt --bc-alpha` (left out of the cache key when 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub bc_alpha: f64,
    /// What learns (`strider adapt --learn`).
    pub learn: Learn,
    /// `strider adapt --critic` (left out of the cache key when empty).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub critic: Vec<usize>,
    /// `strider adapt --critic-warmup`.
    #[serde(default)]
    pub critic_warmup: u64,
    /// `strider adapt --warm-moments` (left out of the cache key when false).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub warm_moments: bool,
    /// `strider adapt --start-row` (left out of the cache key when `mean`, so a
    /// configuration without the key keeps its cached runs).
    #[serde(default, skip_serializing_if = "StartRow::is_mean")]
    pub start_row: StartRow,
    /// `strider adapt --search-horizon` (read with `start_row = "best"`).
    #[serde(
        default = "default_search_horizon",
        skip_serializing_if = "is_default_search_horizon"
    )]
    pub search_horizon: usize,
    /// Adam learning rate of the adaptation (the start of the KL-adaptive rate with
    /// `kl_target`).
    pub learning_rate: f64,
    /// `strider adapt --kl-target` (left out of the cache key when 0, as `anchor`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub kl_target: f64,
    /// `strider adapt --target-kl` (left out of the cache key when 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub target_kl: f64,
    /// `strider adapt --anchor`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub anchor: f64,
    /// Exploration noise σ at the start.
    pub init_std: f64,
    /// The pool file of the blobs' robots (default: the shipped pool).
    #[serde(default)]
    pub pool: Option<PathBuf>,
    /// Other `experiment adapt` output directories to compare with, paired by robot and
    /// seed (`DIR/paired.json`); no part of a run's cache key.
    #[serde(default, skip_serializing)]
    pub compare: Vec<PathBuf>,
    /// `--quick`: these replace the budget, the seeds and the evaluation.
    #[serde(default, skip_serializing)]
    pub quick: Option<Quick>,
}

/// The `[quick]` section.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quick {
    /// Env steps per run.
    pub steps: u64,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Evaluation points.
    pub eval_at: Vec<u64>,
    /// Episodes per ground.
    pub eval_episodes: usize,
}

/// One finished run: both curves and the pool's mean return before and after.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
struct RunResult {
    key: serde_json::Value,
    seed: u64,
    adapted: Vec<Mark>,
    scratch: Vec<Mark>,
    pool_before: f64,
    pool_after: f64,
}

fn load(a: &AdaptExperimentArgs) -> Result<AdaptConfig> {
    let text = std::fs::read_to_string(&a.config)
        .with_context(|| format!("cannot read {}", a.config.display()))?;
    let mut cfg: AdaptConfig = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: {}", a.config.display(), e.to_string().trim_end()))?;
    if a.quick {
        let q = cfg
            .quick
            .clone()
            .with_context(|| format!("{}: no [quick] section", a.config.display()))?;
        cfg.steps = q.steps;
        cfg.seeds = q.seeds;
        cfg.eval_at = q.eval_at;
        cfg.eval_episodes = q.eval_episodes;
    }
    if cfg.policies.len() < cfg.seeds.len() {
        bail!(
            "{}: {} seeds but {} policies (one blob per seed)",
            a.config.display(),
            cfg.seeds.len(),
            cfg.policies.len()
        );
    }
    if cfg.names.is_empty() || cfg.seeds.is_empty() {
        bail!("{}: names and seeds must not be empty", a.config.display());
    }
    Ok(cfg)
}

/// Runs `experiment adapt`.
pub fn run(a: AdaptExperimentArgs) -> Result<()> {
    let cfg = load(&a)?;
    if !cfg.specialists.exists() {
        eprintln!(
            "{} does not exist yet: the runs go ahead, the tables wait for it",
            cfg.specialists.display()
        );
    }
    let pool = load_pool(cfg.pool.as_deref())?;
    let pool_tasks = resolve_tasks(&pool, &["train".to_string()])?;
    let mut robots = Vec::new();
    let total = cfg.names.len() * cfg.seeds.len();
    if let Some(n) = a.only.iter().find(|n| !cfg.names.contains(n)) {
        bail!("--only: `{n}` is not in the config's names {:?}", cfg.names);
    }
    'robots: for (r, name) in cfg.names.iter().enumerate() {
        let train = a.only.is_empty() || a.only.contains(name);
        let mut runs = Vec::new();
        for (k, &seed) in cfg.seeds.iter().enumerate() {
            let step = RunStep {
                name,
                seed,
                k,
                train,
            };
            if train {
                eprintln!(
                    "[{}/{total}] {name} seed {seed}",
                    r * cfg.seeds.len() + k + 1
                );
            }
            match run_one(&a.out, &cfg, &step, &pool_tasks)? {
                Some(run) => runs.push(run),
                None => continue 'robots,
            }
        }
        if !cfg.specialists.exists() {
            // Reported below; the runs are cached.
            continue;
        }
        let specialists = Specialists::load(&[&cfg.specialists])?;
        let summary = summarise(&cfg, name, &runs, &specialists)?;
        let dir = a.out.join(name);
        write_atomic(
            &dir.join("adapt.json"),
            serde_json::to_string_pretty(&summary)?.as_bytes(),
        )?;
        write_panels(
            &dir.join("curves.png"),
            &format!("{name}: adapted vs from scratch"),
            "env steps",
            "mean return",
            &[(name.clone(), lines(&runs, &summary))],
            1,
            (720, 440),
        )?;
        robots.push((name.clone(), runs, summary));
    }
    if !cfg.specialists.exists() {
        eprintln!(
            "the runs are done; the tables need {} (run this command again once it exists)",
            cfg.specialists.display()
        );
        return Ok(());
    }
    if robots.is_empty() {
        bail!("no robot has all its runs yet: run without --only, or with each robot");
    }
    let panels: Vec<(String, Vec<Line>)> = robots
        .iter()
        .map(|(n, runs, s)| (n.clone(), lines(runs, s)))
        .collect();
    write_panels(
        &a.out.join("adapt.png"),
        "Few-shot adaptation to robots outside the family",
        "env steps",
        "mean return",
        &panels,
        panels.len().min(3),
        (480, 340),
    )?;
    let mut md = markdown(&cfg, &robots);
    if !cfg.compare.is_empty() {
        let paired = cfg
            .compare
            .iter()
            .map(|other| paired_against(&robots, cfg.steps, other, a.quick))
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .collect::<Vec<_>>();
        if !paired.is_empty() {
            write_atomic(
                &a.out.join("paired.json"),
                serde_json::to_string_pretty(&paired)?.as_bytes(),
            )?;
            md += &paired_markdown(&robots, &paired);
        }
    }
    write_atomic(&a.out.join("adapt.md"), md.as_bytes())?;
    println!("{md}");
    Ok(())
}

/// Which run: a robot, a seed (the `k`-th), and whether to train it if it is not cached.
struct RunStep<'a> {
    name: &'a str,
    seed: u64,
    k: usize,
    train: bool,
}

/// One robot and seed: cached, or (if `step.train`) adapted and trained from scratch now.
fn run_one(
    out: &Path,
    cfg: &AdaptConfig,
    step: &RunStep<'_>,
    pool_tasks: &[strider_sim::family::Task],
) -> Result<Option<RunResult>> {
    let &RunStep { name, seed, k, .. } = step;
    let dir = out.join(name).join("runs");
    let cache = dir.join(format!("s{seed}.json"));
    let policy = &cfg.policies[k];
    let bytes = read_blob(policy)?;
    let key = json!({
        "config": AdaptConfig { names: Vec::new(), seeds: Vec::new(), policies: Vec::new(), ..cfg.clone() },
        "robot": name, "seed": seed,
        "policy_crc": bytes.get(bytes.len().saturating_sub(4)..),
        "physics": strider_sim::PHYSICS_REVISION,
    });
    if let Ok(b) = std::fs::read(&cache) {
        if let Ok(r) = serde_json::from_slice::<RunResult>(&b) {
            if r.key == key {
                return Ok(Some(r));
            }
        }
    }
    if !step.train {
        return Ok(None);
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let blob_out = dir.join(format!("s{seed}.blob"));
    let args = AdaptArgs {
        policy: policy.clone(),
        robot: cfg.robots.clone(),
        name: Some(name.to_string()),
        steps: cfg.steps,
        out: blob_out.clone(),
        grounds: None,
        seed,
        eval_at: cfg.eval_at.clone(),
        eval_episodes: cfg.eval_episodes,
        init_std: cfg.init_std,
        learning_rate: cfg.learning_rate,
        kl_target: cfg.kl_target,
        target_kl: cfg.target_kl,
        anchor: cfg.anchor,
        algorithm: cfg.algorithm,
        bc_alpha: cfg.bc_alpha,
        learn: cfg.learn,
        critic: cfg.critic.clone(),
        critic_warmup: cfg.critic_warmup,
        warm_moments: cfg.warm_moments,
        start_row: cfg.start_row,
        search_horizon: cfg.search_horizon,
        compare_scratch: true,
        pool: cfg.pool.clone(),
        json: false,
    };
    let o = adapt(&args)?;
    let pool_mean = |path: &Path| -> Result<f64> {
        let bytes = read_blob(path)?;
        let p = policy_of(path, &bytes)?;
        let ev = evaluate(&p, pool_tasks, cfg.eval_episodes, EVAL_SEED)?;
        Ok(ev.iter().map(|e| e.mean_return).sum::<f64>() / ev.len().max(1) as f64)
    };
    let r = RunResult {
        key,
        seed,
        adapted: o.adapted,
        scratch: o.scratch.unwrap_or_default(),
        pool_before: pool_mean(policy)?,
        pool_after: pool_mean(&blob_out)?,
    };
    write_atomic(&cache, serde_json::to_string_pretty(&r)?.as_bytes())?;
    Ok(Some(r))
}

/// Mean return of the runs at each mark (the marks are the same for every seed).
fn curve_mean(runs: &[RunResult], pick: fn(&RunResult) -> &[Mark]) -> Vec<(u64, f64, f64)> {
    let marks = runs.first().map_or(0, |r| pick(r).len());
    (0..marks)
        .map(|i| {
            let v: Vec<f64> = runs
                .iter()
                .filter_map(|r| pick(r).get(i).map(|m| m.mean_return))
                .collect();
            let (m, s) = mean_std(&v);
            (pick(&runs[0])[i].env_steps, m, s)
        })
        .collect()
}

/// `adapt.json` of one robot.
fn summarise(
    cfg: &AdaptConfig,
    name: &str,
    runs: &[RunResult],
    specialists: &Specialists,
) -> Result<serde_json::Value> {
    let adapted = curve_mean(runs, |r| &r.adapted);
    let scratch = curve_mean(runs, |r| &r.scratch);
    let last = |c: &[Mark]| c.last().cloned().context("an empty curve");
    // s = return / specialist per task and seed, over the final marks.
    let mut s = Vec::new();
    let mut spec_returns = Vec::new();
    for r in runs {
        for t in &last(&r.adapted)?.tasks {
            let sp = specialists
                .get(&t.task)
                .with_context(|| format!("no specialist for {}", t.task))?;
            s.push(t.mean_return / sp);
            if r.seed == runs[0].seed {
                spec_returns.push(sp);
            }
        }
    }
    let specialist_return = spec_returns.iter().sum::<f64>() / spec_returns.len().max(1) as f64;
    let (ret, ret_std) = adapted.last().map_or((0.0, 0.0), |&(_, m, s)| (m, s));
    let scratch_return = scratch.last().map_or(0.0, |&(_, m, _)| m);
    let ahead = adapted
        .iter()
        .zip(&scratch)
        .skip(1)
        .all(|(a, b)| a.1 >= b.1);
    let (pool_before, _) = mean_std(&runs.iter().map(|r| r.pool_before).collect::<Vec<_>>());
    let (pool_after, _) = mean_std(&runs.iter().map(|r| r.pool_after).collect::<Vec<_>>());
    let point = |c: &[(u64, f64, f64)]| -> Vec<serde_json::Value> {
        c.iter()
            .map(|&(e, m, s)| json!({"env_steps": e, "mean": m, "std": s}))
            .collect()
    };
    Ok(json!({
        "robot": name,
        "learn": cfg.learn,
        "steps": cfg.steps,
        "seeds": cfg.seeds,
        "policies": cfg.policies,
        "eval_episodes": cfg.eval_episodes,
        "adapted": point(&adapted),
        "scratch": point(&scratch),
        "final": {
            "return": ret,
            "return_std": ret_std,
            "specialist_return": specialist_return,
            "fraction_of_specialist": ret / specialist_return,
            "scratch_return": scratch_return,
            "sns_mean": s.iter().map(|x| x.min(1.2)).sum::<f64>() / s.len().max(1) as f64,
            "ahead_of_scratch_at_every_point": ahead,
        },
        "pool": {"return_before": pool_before, "return_after": pool_after,
                 "change": pool_after / pool_before - 1.0},
        "runs": runs.iter().map(|r| json!({
            "seed": r.seed, "adapted": r.adapted, "scratch": r.scratch,
            "pool_before": r.pool_before, "pool_after": r.pool_after,
        })).collect::<Vec<_>>(),
    }))
}

/// The panel of one robot: adapted and from scratch, mean ± std over seeds, and the
/// specialist's return as a flat line.
fn lines(runs: &[RunResult], summary: &serde_json::Value) -> Vec<Line> {
    let band = |c: &[(u64, f64, f64)]| {
        c.iter()
            .map(|&(e, m, s)| (e as f64, m - s, m + s))
            .collect()
    };
    let pts = |c: &[(u64, f64, f64)]| c.iter().map(|&(e, m, _)| (e as f64, m)).collect();
    let adapted = curve_mean(runs, |r| &r.adapted);
    let scratch = curve_mean(runs, |r| &r.scratch);
    let spec = summary["final"]["specialist_return"]
        .as_f64()
        .unwrap_or(0.0);
    let end = adapted.last().map_or(1.0, |p| p.0 as f64);
    vec![
        Line {
            label: "adapted".into(),
            points: pts(&adapted),
            band: band(&adapted),
        },
        Line {
            label: "from scratch".into(),
            points: pts(&scratch),
            band: band(&scratch),
        },
        Line {
            label: "1M-step specialist".into(),
            points: vec![(0.0, spec), (end, spec)],
            band: Vec::new(),
        },
    ]
}

/// Which blob each seed starts from, in words.
fn blob_rule(cfg: &AdaptConfig) -> String {
    let used = &cfg.policies[..cfg.seeds.len().min(cfg.policies.len())];
    let distinct: std::collections::BTreeSet<_> = used.iter().collect();
    if distinct.len() == used.len() {
        return "each from its own multitask blob".into();
    }
    let list: Vec<String> = cfg
        .seeds
        .iter()
        .zip(used)
        .map(|(s, p)| {
            let run = p
                .parent()
                .and_then(|d| d.file_name())
                .unwrap_or(p.as_os_str());
            format!("{s}: {}", run.to_string_lossy())
        })
        .collect();
    format!("from the multitask blobs {}", list.join(", "))
}

fn markdown(cfg: &AdaptConfig, robots: &[(String, Vec<RunResult>, serde_json::Value)]) -> String {
    let learn = match cfg.learn {
        Learn::Row => "only the new robot's embedding row",
        Learn::Head => "the new robot's embedding row and the policy head",
        Learn::All => "the new robot's embedding row and every network weight",
    };
    let mut md = format!(
        "# Few-shot adaptation to robots outside the family\n\n\
         `strider experiment adapt`: {} env steps per run on every pool ground, {learn} \
         learning (Adam at {}{}{}{}); seeds {:?}, {}; {} deterministic episodes per \
         ground at each evaluation. The specialists: 1M-step single-task PPO per robot and \
         ground (`{}`). Fraction: the adapted return over the specialists' (both mean over \
         the robot's grounds); sns: the mean over grounds and seeds of min(return / \
         specialist, 1.2). Pool: the blob's mean return on the training split before and \
         after adapting.\n\n\
         | robot | adapted | from scratch | specialist | fraction | sns | ahead of scratch at every point | pool before → after |\n\
         |---|---|---|---|---|---|---|---|\n",
        cfg.steps,
        cfg.learning_rate,
        rate_rules(cfg),
        if cfg.critic_warmup > 0 {
            format!(
                ", the critic alone for the first {} env steps{}",
                cfg.critic_warmup,
                if cfg.warm_moments { " with the held policy's Adam moments learning" } else { "" }
            )
        } else {
            String::new()
        },
        if cfg.start_row == StartRow::Best {
            format!(
                ", the row started at the best of the mean row and the pool's rows in \
                 episodes of at most {} steps, counted in the budget",
                cfg.search_horizon
            )
        } else {
            String::new()
        },
        cfg.seeds,
        blob_rule(cfg),
        cfg.eval_episodes,
        cfg.specialists.display()
    );
    for (name, _, s) in robots {
        let f = &s["final"];
        let g = |k: &str| f[k].as_f64().unwrap_or(f64::NAN);
        md += &format!(
            "| {name} | {:.0} ± {:.0} | {:.0} | {:.0} | {:.2} | {:.2} | {} | {:.0} → {:.0} |\n",
            g("return"),
            g("return_std"),
            g("scratch_return"),
            g("specialist_return"),
            g("fraction_of_specialist"),
            g("sns_mean"),
            if f["ahead_of_scratch_at_every_point"].as_bool() == Some(true) {
                "yes"
            } else {
                "no"
            },
            s["pool"]["return_before"].as_f64().unwrap_or(f64::NAN),
            s["pool"]["return_after"].as_f64().unwrap_or(f64::NAN),
        );
    }
    md += "\nCurves per robot: `ROBOT/curves.png`; all robots: `adapt.png`.\n";
    md
}

/// The part of another experiment's `ROBOT/adapt.json` a comparison reads.
#[derive(serde::Deserialize)]
struct OtherRobot {
    steps: u64,
    runs: Vec<OtherRun>,
}

/// One run of it.
#[derive(serde::Deserialize)]
struct OtherRun {
    seed: u64,
    adapted: Vec<Mark>,
}

/// This experiment against the `experiment adapt` output `other`: per robot and seed the
/// difference in the fraction of this robot's specialist at the last evaluation (this −
/// that), over the seeds both ran for every robot, with the two-level bootstrap interval
/// the other experiments use (robots with replacement, then seeds). An experiment of
/// another budget is an error, or with `--quick` (whose budget is not the full one) left
/// out with a note.
fn paired_against(
    robots: &[(String, Vec<RunResult>, serde_json::Value)],
    steps: u64,
    other: &Path,
    quick: bool,
) -> Result<Option<serde_json::Value>> {
    let final_return = |marks: &[Mark]| marks.last().map_or(f64::NAN, |m| m.mean_return);
    let mut diffs = Vec::new();
    for (name, runs, summary) in robots {
        let path = other.join(name).join("adapt.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("compare: cannot read {}", path.display()))?;
        let theirs: OtherRobot = serde_json::from_str(&text)
            .with_context(|| format!("compare: {} is not an adapt.json", path.display()))?;
        if theirs.steps != steps {
            let why = format!(
                "compare: {} ran {} env steps per run, this experiment {steps}",
                path.display(),
                theirs.steps
            );
            if quick {
                eprintln!("{why}: left out of the --quick tables");
                return Ok(None);
            }
            bail!(why);
        }
        let specialist = summary["final"]["specialist_return"]
            .as_f64()
            .unwrap_or(f64::NAN);
        let by_seed: std::collections::BTreeMap<u64, f64> = runs
            .iter()
            .filter_map(|r| {
                let t = theirs.runs.iter().find(|t| t.seed == r.seed)?;
                Some((
                    r.seed,
                    (final_return(&r.adapted) - final_return(&t.adapted)) / specialist,
                ))
            })
            .collect();
        diffs.push((name.clone(), by_seed));
    }
    let seeds: Vec<u64> = diffs
        .first()
        .map(|(_, d)| d.keys().copied())
        .into_iter()
        .flatten()
        .filter(|s| diffs.iter().all(|(_, d)| d.contains_key(s)))
        .collect();
    if seeds.is_empty() {
        bail!(
            "compare: {} has no seed in common with this experiment for every robot",
            other.display()
        );
    }
    let d: Vec<Vec<f64>> = seeds
        .iter()
        .map(|s| diffs.iter().map(|(_, d)| d[s]).collect())
        .collect();
    let (mean_diff, ci95) = strider::score::paired_diffs(&d);
    let per_robot: serde_json::Map<String, serde_json::Value> = diffs
        .iter()
        .map(|(name, by_seed)| {
            let v: Vec<f64> = seeds.iter().map(|s| by_seed[s]).collect();
            (name.clone(), json!(mean_std(&v).0))
        })
        .collect();
    Ok(Some(json!({
        "against": other, "seeds": seeds, "mean_diff": mean_diff, "ci95": ci95,
        "per_robot": per_robot,
    })))
}

/// The `compare` section of `adapt.md`.
fn paired_markdown(
    robots: &[(String, Vec<RunResult>, serde_json::Value)],
    paired: &[serde_json::Value],
) -> String {
    let names: Vec<&str> = robots.iter().map(|(n, _, _)| n.as_str()).collect();
    let mut md = format!(
        "\nPaired against other experiments (`compare`): this − that in the fraction of the \
         specialist at the last evaluation, per robot the mean over the seeds both ran; \
         overall over every (robot, seed), with a two-level bootstrap 95 % interval (robots, \
         then seeds).\n\n| against | seeds | {} | all [95 % CI] |\n|---|---|{}---|\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    for p in paired {
        let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
        let cells: Vec<String> = names
            .iter()
            .map(|n| format!("{:+.3}", f(&p["per_robot"][*n])))
            .collect();
        md += &format!(
            "| `{}` | {} | {} | {:+.3} [{:+.3}, {:+.3}] |\n",
            p["against"].as_str().unwrap_or("?"),
            p["seeds"].as_array().map_or(0, Vec::len),
            cells.join(" | "),
            f(&p["mean_diff"]),
            f(&p["ci95"][0]),
            f(&p["ci95"][1]),
        );
    }
    md
}
