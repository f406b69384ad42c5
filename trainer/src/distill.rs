//! A run's `[distill]` section: which per-task teachers a training run distils while PPO
//! trains ([`crate::ppo::teacher`]) and how strongly, and finding each task's teacher in a
//! `strider experiment specialists` directory.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Distillation settings (off unless `teachers` is set). The defaults are the multitask
/// recipe's: 1M env steps of DAgger pretraining, then the weight falling from 1 to 0 over
/// the run except on the tasks where the student lags its teacher (below 0.9 of its
/// return), where it stays at 1.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// A `strider experiment specialists` output directory: each task's teacher is its
    /// specialist seed with the highest evaluated mean return (`specialists.json`), read
    /// from `runs/ROBOT_GROUND-sSEED/policy.blob`.
    pub teachers: Option<PathBuf>,
    /// The distillation term's weight at the start.
    pub coef: f64,
    /// The env step at which the weight has decayed linearly to `floor`, from `coef` at the
    /// end of pretraining (default: the run's budget).
    pub decay_steps: Option<u64>,
    /// The weight's lower bound once it has decayed (0: plain PPO from `decay_steps` on;
    /// `coef`: the weight held throughout, the student always pulled toward its teachers).
    pub floor: f64,
    /// Env steps of pure distillation at the start (DAgger: the teacher drives with a
    /// probability falling from 1 to 0, PPO's surrogate is off).
    pub pretrain_steps: u64,
    /// Holds the floor only where the student lags (0: on every task): on a task whose
    /// training-episode return, a moving average over its last ~20 episodes, is below
    /// `gate` × its teacher's evaluated mean return; elsewhere the weight decays to 0.
    pub gate: f64,
    /// The student's initial log standard deviation of its action noise (default: the
    /// network's initialisation, 0): a distilled student explores around its teachers'
    /// actions rather than with unit noise.
    pub log_std: Option<f64>,
}

impl Default for DistillConfig {
    fn default() -> Self {
        DistillConfig {
            teachers: None,
            coef: 1.0,
            decay_steps: None,
            floor: 1.0,
            pretrain_steps: 1_000_000,
            gate: 0.9,
            log_std: None,
        }
    }
}

/// A specialist run's directory name: `ROBOT_GROUND-sSEED` (no colon in a path).
pub fn specialist_run_name(task: &str, seed: u64) -> String {
    format!("{}-s{seed}", task.replace(':', "_"))
}

/// One task's teacher, from a specialists directory.
#[derive(Clone, Debug)]
pub struct Teacher {
    /// The task, `ROBOT:GROUND`.
    pub task: String,
    /// Its policy blob.
    pub blob: Vec<u8>,
    /// Its evaluated mean return (`specialists.json`).
    pub mean_return: f64,
}

/// Each task's teacher from the specialists directory `dir`, in `tasks`' order.
pub fn load_teachers(dir: &Path, tasks: &[String]) -> Result<Vec<Teacher>> {
    let index = dir.join("specialists.json");
    let bytes = std::fs::read(&index)
        .with_context(|| format!("[distill] teachers: cannot read {}", index.display()))?;
    let v: serde_json::Value =
        serde_json::from_slice(&bytes).with_context(|| format!("{}: not JSON", index.display()))?;
    let entries = v["tasks"]
        .as_array()
        .with_context(|| format!("{}: no \"tasks\" list", index.display()))?;
    tasks
        .iter()
        .map(|task| {
            let entry = entries
                .iter()
                .find(|e| e["task"].as_str() == Some(task))
                .with_context(|| format!("{}: no specialist for {task}", index.display()))?;
            let (best, mean_return, run) = best_seed(entry)
                .with_context(|| format!("{}: {task} has no evaluated seed", index.display()))?;
            // The run's directory as the table records it (a reused run may lie in
            // another specialists directory), else the experiment's own name for it.
            let run = run.unwrap_or_else(|| format!("runs/{}", specialist_run_name(task, best)));
            let blob = dir.join(run).join("policy.blob");
            let bytes = std::fs::read(&blob)
                .with_context(|| format!("teacher of {task}: cannot read {}", blob.display()))?;
            Ok(Teacher {
                task: task.clone(),
                blob: bytes,
                mean_return,
            })
        })
        .collect()
}

/// The seed with the highest mean return of one `specialists.json` task entry, that return,
/// and its run directory relative to the table's if recorded.
fn best_seed(entry: &serde_json::Value) -> Option<(u64, f64, Option<String>)> {
    let seeds = entry["seeds"].as_array()?;
    let mut best: Option<(u64, f64, Option<String>)> = None;
    for s in seeds {
        let (Some(seed), Some(r)) = (s["seed"].as_u64(), s["mean_return"].as_f64()) else {
            continue;
        };
        if best.as_ref().is_none_or(|&(_, b, _)| r > b) {
            best = Some((seed, r, s["run"].as_str().map(str::to_owned)));
        }
    }
    best
}

/// Checks the settings before a run starts.
pub fn check(cfg: &DistillConfig) -> Result<()> {
    if cfg.teachers.is_some() && !(cfg.coef.is_finite() && cfg.coef >= 0.0) {
        bail!(
            "[distill] coef must be a finite number ≥ 0, not {}",
            cfg.coef
        );
    }
    if cfg.teachers.is_some() && !(0.0..=cfg.coef).contains(&cfg.floor) {
        bail!(
            "[distill] floor must lie in [0, coef = {}], not {}",
            cfg.coef,
            cfg.floor
        );
    }
    if cfg.teachers.is_some() && !(cfg.gate.is_finite() && (0.0..=2.0).contains(&cfg.gate)) {
        bail!("[distill] gate must lie in [0, 2], not {}", cfg.gate);
    }
    if cfg.teachers.is_some() && cfg.gate > 0.0 && cfg.floor == 0.0 {
        bail!("[distill] gate holds the floor on the tasks where the student lags: set a floor > 0 (e.g. floor = coef)");
    }
    if cfg.log_std.is_some_and(|v| !(-5.0..=2.0).contains(&v)) {
        bail!("[distill] log_std must lie in [-5, 2]");
    }
    if cfg.decay_steps == Some(0) {
        bail!("[distill] decay_steps must be at least 1 (leave it out to decay over the run)");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_seed_is_the_highest_mean_return() {
        let e: serde_json::Value = serde_json::json!({"seeds": [
            {"seed": 1, "mean_return": 10.0},
            {"seed": 2, "mean_return": 30.0},
            {"seed": 3, "mean_return": 20.0}]});
        assert_eq!(best_seed(&e), Some((2, 30.0, None)));
        assert_eq!(best_seed(&serde_json::json!({"seeds": []})), None);
        let e: serde_json::Value = serde_json::json!({"seeds": [
            {"seed": 1, "mean_return": 10.0, "run": "../train/runs/a-s1"}]});
        assert_eq!(
            best_seed(&e),
            Some((1, 10.0, Some("../train/runs/a-s1".into())))
        );
    }

    #[test]
    fn a_run_name_has_no_colon() {
        assert_eq!(specialist_run_name("hopper-03:ice", 2), "hopper-03_ice-s2");
    }
}
