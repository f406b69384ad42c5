//! `strider experiment robustness`: policies over a lossy bus. Every blob runs
//! hardware-in-the-loop in process (the controller on virtual time, deterministic) on each
//! task under a grid of link conditions — frames dropped, corrupted, delayed and jittered
//! in both directions by the seeded injector — and the return is compared with the same
//! episodes on a clean link. Every command the robot applied is checked: none may be NaN or
//! outside the action limits, whatever the link does.

use super::mean_std;
use anyhow::{bail, Context, Result};
use clap::Args;
use rayon::prelude::*;
use serde_json::json;
use std::path::PathBuf;
use strider::eval::EVAL_SEED;
use strider::files::write_atomic;
use strider::hil::{hil_config_ids, run_inproc, ControllerSetup};
use strider::plot::{write_panels, Line};
use strider::tasks::{load_pool, resolve_tasks, task_ids};
use strider_runtime::controller::TickMode;
use strider_sim::env::{Env, EnvConfig};
use strider_sim::hil::faults::FaultConfig;

/// Options of `experiment robustness`.
#[derive(Args)]
pub struct RobustnessArgs {
    /// Policy blobs (several after the flag, or the flag repeated: one row set per blob;
    /// its method names it).
    #[arg(long, required = true, num_args = 1..)]
    policy: Vec<PathBuf>,
    /// Tasks: `train`, `unseen` or `ROBOT:GROUND[,…]`.
    #[arg(long, default_value = "train")]
    tasks: String,
    /// Episodes per task and condition (episode `k` seeded as `strider eval`'s).
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 3)]
    episodes: usize,
    /// Seed of the fault injector.
    #[arg(long, default_value_t = 1)]
    fault_seed: u64,
    /// The controller's loss tolerance.
    #[command(flatten)]
    tolerance: strider::hil::LossTolerance,
    /// Where `robustness.md`, `robustness.json` and `robustness.png` go.
    #[arg(long)]
    out: PathBuf,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
}

/// The link conditions: drops of 0–20 % with and without 1 % corruption, then a delay with
/// as much jitter of a quarter and of half a control period.
fn conditions(period_us: u64) -> Vec<FaultConfig> {
    let mut v = Vec::new();
    for corrupt_pct in [0.0, 1.0] {
        for drop_pct in [0.0, 1.0, 2.0, 5.0, 10.0, 20.0] {
            v.push(FaultConfig {
                drop_pct,
                corrupt_pct,
                ..FaultConfig::default()
            });
        }
    }
    for part in [4, 2] {
        v.push(FaultConfig {
            delay_us: period_us / part,
            jitter_us: period_us / part,
            ..FaultConfig::default()
        });
    }
    v
}

/// One blob's (drop %, fraction of clean) points at one corruption rate; a method's
/// curves are kept per corruption rate (0 and 1 %).
type Curve = Vec<(f64, f64)>;

/// One (policy, condition) over every task.
struct Cell {
    faults: FaultConfig,
    /// Per task: mean return and mean length over the episodes.
    per_task: Vec<(f64, f64)>,
    bad_commands: u64,
    commands: u64,
    deadline_misses: u64,
    safe_cycles: u64,
    faults_raised: u64,
}

/// Runs `experiment robustness`.
pub fn run(a: RobustnessArgs) -> Result<()> {
    let pool = load_pool(a.pool.as_deref())?;
    let tasks = resolve_tasks(&pool, std::slice::from_ref(&a.tasks))?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut rows = Vec::new();
    let mut curves: Vec<(&'static str, [Vec<Curve>; 2])> = Vec::new();
    let mut md = format!(
        "# Policies over a lossy bus\n\nIn-process HIL (the controller on virtual time; a missing reading held {} period(s) past the sensor timeout, {}, each command sent {} time(s)), {} episode(s) per task on `{}` seeded {EVAL_SEED} + k, faults injected in both directions (seed {}). `fraction of clean`: the mean over tasks of the return divided by the same task's clean-link return.\n\n\
         | method | drop % | corrupt % | delay ms | jitter ms | mean return | fraction of clean | episode length | deadline misses | safe cycles | SafeStops | bad commands |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        a.tolerance.hold_periods,
        if a.tolerance.extrapolate_held {
            "extrapolated by its rates"
        } else {
            "not extrapolated"
        },
        a.tolerance.command_repeat,
        a.episodes,
        a.tasks,
        a.fault_seed
    );
    for path in &a.policy {
        let bytes = strider::files::read_blob(path)?;
        let policy = strider::files::policy_of(path, &bytes)?;
        let method = strider::train::Method::of_kind(policy.manifest.arch.model).name();
        let period = policy.manifest.control_period_us as u64;
        let cells: Vec<Cell> = conditions(period)
            .into_iter()
            .map(|faults| run_condition(&bytes, &tasks, faults, &a))
            .collect::<Result<_>>()?;
        let clean = &cells[0].per_task;
        let mut drop_lines = [Vec::new(), Vec::new()];
        for c in &cells {
            let fraction = mean_fraction(&c.per_task, clean);
            let (ret, _) = mean_std(&c.per_task.iter().map(|t| t.0).collect::<Vec<_>>());
            let (len, _) = mean_std(&c.per_task.iter().map(|t| t.1).collect::<Vec<_>>());
            let f = &c.faults;
            let (delay_ms, jitter_ms) = (f.delay_us as f64 / 1e3, f.jitter_us as f64 / 1e3);
            if f.delay_us == 0 {
                drop_lines[usize::from(f.corrupt_pct > 0.0)].push((f.drop_pct, fraction));
            }
            md.push_str(&format!(
                "| {method} | {} | {} | {delay_ms} | {jitter_ms} | {ret:.1} | {fraction:.3} | {len:.1} | {} | {} | {} | {} of {} |\n",
                f.drop_pct, f.corrupt_pct, c.deadline_misses, c.safe_cycles, c.faults_raised, c.bad_commands, c.commands
            ));
            rows.push(json!({
                "method": method, "policy": path.display().to_string(),
                "drop_pct": f.drop_pct, "corrupt_pct": f.corrupt_pct,
                "delay_ms": delay_ms, "jitter_ms": jitter_ms,
                "mean_return": ret, "fraction_of_clean": fraction, "mean_length": len,
                "deadline_misses": c.deadline_misses, "safe_cycles": c.safe_cycles,
                "faults_raised": c.faults_raised, "bad_commands": c.bad_commands,
                "commands": c.commands,
                "tasks": tasks.iter().zip(&c.per_task).map(|(t, r)| json!({"task": t.name, "mean_return": r.0, "mean_length": r.1})).collect::<Vec<_>>(),
            }));
        }
        match curves.iter_mut().find(|c| c.0 == method) {
            Some(c) => {
                for (k, l) in drop_lines.into_iter().enumerate() {
                    c.1[k].push(l);
                }
            }
            None => curves.push((method, drop_lines.map(|l| vec![l]))),
        }
    }
    let out = json!({
        "meta": {"tasks": a.tasks, "episodes": a.episodes, "eval_seed": EVAL_SEED, "fault_seed": a.fault_seed, "transport": "inproc", "hold_periods": a.tolerance.hold_periods, "extrapolate_held": a.tolerance.extrapolate_held, "command_repeat": a.tolerance.command_repeat},
        "conditions": rows,
    });
    write_atomic(
        &a.out.join("robustness.json"),
        &serde_json::to_vec_pretty(&out)?,
    )?;
    write_atomic(&a.out.join("robustness.md"), md.as_bytes())?;
    let panels: Vec<(String, Vec<Line>)> = ["no frame corrupted", "1 % of frames corrupted"]
        .iter()
        .enumerate()
        .map(|(k, title)| {
            let lines = curves.iter().map(|(m, c)| mean_line(m, &c[k])).collect();
            (title.to_string(), lines)
        })
        .collect();
    write_panels(
        &a.out.join("robustness.png"),
        "Return over a lossy bus / clean-link return: each method's mean over its blobs, their range as a band",
        "frames dropped (%)",
        "fraction of clean return",
        &panels,
        2,
        (560, 420),
    )?;
    print!("{md}");
    Ok(())
}

/// The mean over `blobs` (each a list of (x, y) at the same x) with their range as the band.
fn mean_line(label: &str, blobs: &[Curve]) -> Line {
    let n = blobs.first().map_or(0, Vec::len);
    let at = |i: usize| blobs.iter().map(move |b| b[i].1);
    let mut line = Line {
        label: label.to_owned(),
        points: Vec::new(),
        band: Vec::new(),
    };
    for i in 0..n {
        let x = blobs[0][i].0;
        let mean = at(i).sum::<f64>() / blobs.len() as f64;
        let lo = at(i).fold(f64::INFINITY, f64::min);
        let hi = at(i).fold(f64::NEG_INFINITY, f64::max);
        line.points.push((x, mean));
        line.band.push((x, lo, hi));
    }
    line
}

/// The mean over tasks of each task's return divided by its clean-link return (tasks whose
/// clean return is not positive are left out).
fn mean_fraction(per_task: &[(f64, f64)], clean: &[(f64, f64)]) -> f64 {
    let f: Vec<f64> = per_task
        .iter()
        .zip(clean)
        .filter(|(_, c)| c.0 > 0.0)
        .map(|(t, c)| t.0 / c.0)
        .collect();
    f.iter().sum::<f64>() / f.len().max(1) as f64
}

/// Every task under `faults`, in parallel; the commands checked.
fn run_condition(
    bytes: &[u8],
    tasks: &[strider_sim::family::Task],
    faults: FaultConfig,
    a: &RobustnessArgs,
) -> Result<Cell> {
    let results: Vec<Result<_>> = tasks
        .par_iter()
        .map(|task| {
            let policy = strider_runtime::blob::Policy::from_bytes(bytes)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let (low, high) = action_limits(&policy);
            let (robot, ground) = task_ids(&policy, task)?;
            let mut config = hil_config_ids(&policy, robot, ground, a.episodes, EVAL_SEED);
            config.faults = FaultConfig {
                seed: a.fault_seed,
                ..faults
            };
            config.record_actions = true;
            let mut env = Env::new(
                &task.robot,
                &task.ground,
                EnvConfig::of(&task.robot),
                EVAL_SEED,
            );
            let setup = ControllerSetup {
                tolerance: a.tolerance,
                ..TickMode::SensorSet.into()
            };
            let (r, _) = run_inproc(policy, setup, &mut env, &config, None, |_, _| {});
            let r = r.map_err(|e| anyhow::anyhow!("{}: {e}", task.name))?;
            let joints = low.len().max(1);
            let bad = r
                .actions
                .chunks(joints)
                .filter(|c| {
                    c.iter()
                        .enumerate()
                        .any(|(k, &v)| !v.is_finite() || v < low[k] || v > high[k])
                })
                .count() as u64;
            Ok((r, bad))
        })
        .collect();
    let mut cell = Cell {
        faults,
        per_task: Vec::new(),
        bad_commands: 0,
        commands: 0,
        deadline_misses: 0,
        safe_cycles: 0,
        faults_raised: 0,
    };
    for r in results {
        let (r, bad) = r?;
        if r.episodes.is_empty() {
            bail!("a HIL run finished no episode");
        }
        let n = r.episodes.len() as f64;
        cell.per_task.push((
            r.episodes.iter().map(|e| e.ret).sum::<f64>() / n,
            r.episodes.iter().map(|e| e.length as f64).sum::<f64>() / n,
        ));
        cell.bad_commands += bad;
        cell.commands += r.cycles;
        cell.deadline_misses += r.deadline_misses;
        cell.safe_cycles += r.safe_cycles;
        cell.faults_raised += r.faults_raised;
    }
    Ok(cell)
}

/// The blob's action limits.
fn action_limits(p: &strider_runtime::blob::Policy<'_>) -> (Vec<f32>, Vec<f32>) {
    use strider_runtime::blob::Role;
    let get = |role| {
        p.tensor(role)
            .map(|t| (0..t.len()).map(|i| t.get(i)).collect())
            .unwrap_or_default()
    };
    (get(Role::ActionLow), get(Role::ActionHigh))
}
