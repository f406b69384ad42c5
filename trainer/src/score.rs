//! The specialist-normalised score: how much of a single-task specialist's return one
//! policy keeps, task by task — what a user gives up by flashing one policy for the whole
//! pool instead of training one per robot and ground.
//!
//! Per task and seed, s = R_method / R_specialist (the specialist's return is its mean over
//! its seeds, `strider experiment specialists`). Over a method's seeds:
//! - `sns_mean`: each seed's mean over tasks of min(s, 1.2), then their mean, std and a
//!   95 % t-interval over seeds (the clip keeps one easy task from hiding a failed one);
//! - `sns_iqm`: the interquartile mean of min(s, 1.2) over every (task, seed) pair, with
//!   `sns_ci95`, a percentile bootstrap interval that resamples tasks and, within each
//!   drawn task, seeds (both with replacement);
//! - `sns_worst`: the lowest task's s, each task's s averaged over seeds;
//! - `sns_coverage_80`: the share of tasks whose seed-averaged s is at least 0.8.
//!
//! Two methods on the same seeds compare by [`paired`]: the per-(task, seed) differences of
//! min(s, 1.2), their mean and the same two-level bootstrap interval.

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::path::Path;

/// Scores are clipped here before averaging.
pub const CLIP: f64 = 1.2;
/// Bootstrap resamples.
pub const RESAMPLES: usize = 10_000;
/// Seed of the bootstrap's generator (the intervals are reproducible).
const BOOTSTRAP_SEED: u64 = 0x5C0BE;

/// The specialists' returns, per task name.
#[derive(Clone, Debug, Default)]
pub struct Specialists {
    returns: BTreeMap<String, f64>,
}

impl Specialists {
    /// Reads one or more `specialists.json` files (later files win for a task in several).
    pub fn load(paths: &[impl AsRef<Path>]) -> Result<Specialists> {
        let mut returns = BTreeMap::new();
        for p in paths {
            let p = p.as_ref();
            let bytes = std::fs::read(p).with_context(|| format!("cannot read {}", p.display()))?;
            let v: serde_json::Value = serde_json::from_slice(&bytes)
                .with_context(|| format!("{}: not JSON", p.display()))?;
            let tasks = v["tasks"]
                .as_array()
                .with_context(|| format!("{}: no \"tasks\" list", p.display()))?;
            for t in tasks {
                let (Some(name), Some(r)) = (t["task"].as_str(), t["mean_return"]["mean"].as_f64())
                else {
                    bail!(
                        "{}: a task without \"task\" and \"mean_return\".\"mean\"",
                        p.display()
                    );
                };
                returns.insert(name.to_owned(), r);
            }
        }
        Ok(Specialists { returns })
    }

    /// From task names and returns.
    pub fn from_returns(returns: impl IntoIterator<Item = (String, f64)>) -> Specialists {
        Specialists {
            returns: returns.into_iter().collect(),
        }
    }

    /// The specialist's return on `task`.
    pub fn get(&self, task: &str) -> Option<f64> {
        self.returns.get(task).copied()
    }

    /// No specialists at all.
    pub fn is_empty(&self) -> bool {
        self.returns.is_empty()
    }
}

/// One seed's evaluation: per task, its mean return.
pub type TaskReturns = Vec<(String, f64)>;

/// One method's scores s = R / R_specialist, `[seed][task]` (unclipped).
#[derive(Clone, Debug)]
pub struct Scores {
    /// Task names, in column order.
    pub tasks: Vec<String>,
    /// Per seed, per task.
    pub s: Vec<Vec<f64>>,
}

/// Mean, sample standard deviation and a 95 % t-interval.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Interval {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for one value).
    pub std: f64,
    /// 95 % interval of the mean.
    pub ci95: [f64; 2],
}

/// A method's specialist-normalised summary (see the module's definitions).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Mean over tasks of min(s, 1.2), over seeds.
    pub sns_mean: Interval,
    /// Interquartile mean of min(s, 1.2) over (task, seed).
    pub sns_iqm: f64,
    /// Its bootstrap 95 % interval.
    pub sns_ci95: [f64; 2],
    /// The lowest task's seed-averaged s.
    pub sns_worst: f64,
    /// That task.
    pub worst_task: String,
    /// Share of tasks with seed-averaged s ≥ 0.8.
    pub sns_coverage_80: f64,
    /// Tasks scored.
    pub n_tasks: usize,
    /// Seeds scored.
    pub n_seeds: usize,
}

/// A paired comparison of two methods on the same tasks and seeds.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Paired {
    /// Mean over (task, seed) of min(s_a, 1.2) − min(s_b, 1.2).
    pub mean_diff: f64,
    /// Two-level bootstrap 95 % interval of it.
    pub ci95: [f64; 2],
    /// Per task, the difference averaged over seeds.
    pub per_task: Vec<(String, f64)>,
}

impl Scores {
    /// The scores of per-seed evaluations `[seed] → [(task, return)]`; every task needs a
    /// specialist with a positive return, and every seed the same tasks.
    pub fn new(per_seed: &[TaskReturns], specialists: &Specialists) -> Result<Scores> {
        let Some(first) = per_seed.first() else {
            bail!("no seeds to score");
        };
        let tasks: Vec<String> = first.iter().map(|(t, _)| t.clone()).collect();
        let mut s = Vec::new();
        for seed in per_seed {
            let names: Vec<&String> = seed.iter().map(|(t, _)| t).collect();
            if names.len() != tasks.len() || names.iter().zip(&tasks).any(|(a, b)| *a != b) {
                bail!("the seeds were evaluated on different tasks");
            }
            let mut row = Vec::new();
            for (task, r) in seed {
                let spec = specialists
                    .get(task)
                    .with_context(|| format!("no specialist for {task}"))?;
                if spec <= 0.0 {
                    bail!("the specialist of {task} has return {spec}: cannot normalise by it");
                }
                row.push(r / spec);
            }
            s.push(row);
        }
        Ok(Scores { tasks, s })
    }

    /// The scores of the tasks for which `keep` holds.
    pub fn subset(&self, keep: impl Fn(&str) -> bool) -> Scores {
        let cols: Vec<usize> = (0..self.tasks.len())
            .filter(|&k| keep(&self.tasks[k]))
            .collect();
        Scores {
            tasks: cols.iter().map(|&k| self.tasks[k].clone()).collect(),
            s: self
                .s
                .iter()
                .map(|row| cols.iter().map(|&k| row[k]).collect())
                .collect(),
        }
    }

    /// Each task's s averaged over seeds.
    pub fn task_means(&self) -> Vec<f64> {
        let n = self.s.len().max(1) as f64;
        (0..self.tasks.len())
            .map(|k| self.s.iter().map(|row| row[k]).sum::<f64>() / n)
            .collect()
    }

    /// The summary statistics (module doc).
    pub fn summary(&self) -> Summary {
        let clipped: Vec<Vec<f64>> = self
            .s
            .iter()
            .map(|row| row.iter().map(|&v| v.min(CLIP)).collect())
            .collect();
        let per_seed: Vec<f64> = clipped.iter().map(|row| mean(row)).collect();
        let task_means = self.task_means();
        let (worst_k, worst) = task_means
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::NAN));
        let covered = task_means.iter().filter(|&&v| v >= 0.8).count();
        let all: Vec<f64> = clipped.iter().flatten().copied().collect();
        Summary {
            sns_mean: interval(&per_seed),
            sns_iqm: iqm(&all),
            sns_ci95: bootstrap(&clipped, iqm),
            sns_worst: worst,
            worst_task: self.tasks.get(worst_k).cloned().unwrap_or_default(),
            sns_coverage_80: covered as f64 / self.tasks.len().max(1) as f64,
            n_tasks: self.tasks.len(),
            n_seeds: self.s.len(),
        }
    }
}

/// `a` against `b` on the same tasks and seeds (seeds matched by position: evaluate both on
/// the same seed list).
pub fn paired(a: &Scores, b: &Scores) -> Result<Paired> {
    if a.tasks != b.tasks || a.s.len() != b.s.len() {
        bail!("a paired comparison needs the same tasks and the same number of seeds");
    }
    let d: Vec<Vec<f64>> =
        a.s.iter()
            .zip(&b.s)
            .map(|(ra, rb)| {
                ra.iter()
                    .zip(rb)
                    .map(|(x, y)| x.min(CLIP) - y.min(CLIP))
                    .collect()
            })
            .collect();
    let n = d.len().max(1) as f64;
    let per_task = (0..a.tasks.len())
        .map(|k| (a.tasks[k].clone(), d.iter().map(|r| r[k]).sum::<f64>() / n))
        .collect();
    let (mean_diff, ci95) = paired_diffs(&d);
    Ok(Paired {
        mean_diff,
        ci95,
        per_task,
    })
}

/// Mean and two-level bootstrap 95 % interval (as [`paired`]'s) of differences
/// `d[seed][unit]` already taken, for units that are not tasks — robots, say.
pub fn paired_diffs(d: &[Vec<f64>]) -> (f64, [f64; 2]) {
    let flat: Vec<f64> = d.iter().flatten().copied().collect();
    (mean(&flat), bootstrap(d, mean))
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Mean, std and 95 % t-interval of `v`.
pub fn interval(v: &[f64]) -> Interval {
    let m = mean(v);
    let n = v.len();
    let std = if n > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    let half = if n > 1 {
        t_975(n - 1) * std / (n as f64).sqrt()
    } else {
        0.0
    };
    Interval {
        mean: m,
        std,
        ci95: [m - half, m + half],
    }
}

/// Student's t two-sided 95 % quantile for `dof` degrees of freedom.
fn t_975(dof: usize) -> f64 {
    const T: [f64; 10] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    ];
    match dof {
        0 => f64::NAN,
        1..=10 => T[dof - 1],
        11..=20 => 2.086 + (2.228 - 2.086) * (20 - dof) as f64 / 10.0,
        21..=30 => 2.042 + (2.086 - 2.042) * (30 - dof) as f64 / 10.0,
        _ => 1.96,
    }
}

/// The interquartile mean: the mean of the middle half, the quartiles' values weighted by
/// the part of them inside it (as rliable's `scipy.stats.trim_mean(…, 0.25)` for whole
/// quarters).
pub fn iqm(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len() as f64;
    let (lo, hi) = (n * 0.25, n * 0.75);
    let mut sum = 0.0;
    for (i, &x) in s.iter().enumerate() {
        let (a, b) = (i as f64, i as f64 + 1.0);
        let w = (b.min(hi) - a.max(lo)).max(0.0);
        sum += w * x;
    }
    sum / (hi - lo)
}

/// Percentile 95 % interval of `stat` over two-level resamples of `x[seed][task]`: tasks
/// with replacement, then for each drawn task its seeds with replacement.
fn bootstrap(x: &[Vec<f64>], stat: fn(&[f64]) -> f64) -> [f64; 2] {
    let seeds = x.len();
    let tasks = x.first().map_or(0, Vec::len);
    if seeds == 0 || tasks == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = rand::rngs::SmallRng::seed_from_u64(BOOTSTRAP_SEED);
    let mut draws = Vec::with_capacity(RESAMPLES);
    let mut sample = Vec::with_capacity(seeds * tasks);
    for _ in 0..RESAMPLES {
        sample.clear();
        for _ in 0..tasks {
            let k = rng.random_range(0..tasks);
            for _ in 0..seeds {
                sample.push(x[rng.random_range(0..seeds)][k]);
            }
        }
        draws.push(stat(&sample));
    }
    draws.sort_by(f64::total_cmp);
    let at = |q: f64| draws[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    [at(0.025), at(0.975)]
}

/// The ground of a `ROBOT:GROUND` task name.
pub fn ground_of(task: &str) -> &str {
    task.split_once(':').map_or(task, |(_, g)| g)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn specialists() -> Specialists {
        Specialists::from_returns([
            ("r0:ice".to_string(), 1000.0),
            ("r1:snow".to_string(), 2000.0),
            ("r2:ice".to_string(), 500.0),
            ("r3:grass".to_string(), 4000.0),
        ])
    }

    fn evals(rets: [f64; 4]) -> Vec<(String, f64)> {
        ["r0:ice", "r1:snow", "r2:ice", "r3:grass"]
            .iter()
            .zip(rets)
            .map(|(t, r)| (t.to_string(), r))
            .collect()
    }

    #[test]
    fn summary_follows_the_definitions() {
        // s per seed: [0.9, 0.5, 2.0, 0.75] and [0.8, 0.5, 1.0, 0.9].
        let per_seed = [
            evals([900.0, 1000.0, 1000.0, 3000.0]),
            evals([800.0, 1000.0, 500.0, 3600.0]),
        ];
        let s = Scores::new(&per_seed, &specialists()).unwrap();
        let sum = s.summary();
        // Clipped: seed 1 [0.9, 0.5, 1.2, 0.75] → 0.8375; seed 2 → 0.8.
        assert!((sum.sns_mean.mean - 0.81875).abs() < 1e-12);
        assert!(sum.sns_mean.ci95[0] < 0.8 && sum.sns_mean.ci95[1] > 0.84);
        // Seed-averaged s: [0.85, 0.5, 1.5, 0.825].
        assert!((sum.sns_worst - 0.5).abs() < 1e-12);
        assert_eq!(sum.worst_task, "r1:snow");
        assert!((sum.sns_coverage_80 - 0.75).abs() < 1e-12);
        // IQM of the 8 clipped values: the middle four of
        // [0.5, 0.5, 0.75, 0.8, 0.9, 0.9, 1.0, 1.2] → 0.8375.
        assert!((sum.sns_iqm - 0.8375).abs() < 1e-12);
        assert!(sum.sns_ci95[0] <= sum.sns_iqm && sum.sns_iqm <= sum.sns_ci95[1]);
        let ice = s.subset(|t| ground_of(t) == "ice").summary();
        assert_eq!(ice.n_tasks, 2);
        assert!((ice.sns_worst - 0.85).abs() < 1e-12);
    }

    #[test]
    fn paired_differences_and_their_interval() {
        let a = Scores::new(
            &vec![evals([1000.0, 2000.0, 500.0, 4000.0]); 3],
            &specialists(),
        )
        .unwrap();
        let b = Scores::new(
            &vec![evals([500.0, 1000.0, 250.0, 2000.0]); 3],
            &specialists(),
        )
        .unwrap();
        let p = paired(&a, &b).unwrap();
        assert!((p.mean_diff - 0.5).abs() < 1e-12);
        assert!((p.ci95[0] - 0.5).abs() < 1e-12 && (p.ci95[1] - 0.5).abs() < 1e-12);
        // Not the same tasks: an error, not a number.
        let fewer = a.subset(|t| t != "r0:ice");
        assert!(paired(&fewer, &b).is_err());
        // A spread of differences gives an interval around their mean that excludes zero.
        let c = Scores::new(
            &[
                evals([600.0, 1500.0, 300.0, 2000.0]),
                evals([550.0, 1100.0, 400.0, 2400.0]),
                evals([700.0, 1200.0, 260.0, 2100.0]),
            ],
            &specialists(),
        )
        .unwrap();
        let q = paired(&c, &b).unwrap();
        assert!(q.ci95[0] > 0.0 && q.ci95[0] < q.mean_diff && q.mean_diff < q.ci95[1]);
    }

    #[test]
    fn missing_specialist_is_an_error() {
        let per_seed = [vec![("r9:ice".to_string(), 10.0)]];
        let e = Scores::new(&per_seed, &specialists()).unwrap_err();
        assert!(e.to_string().contains("no specialist for r9:ice"), "{e}");
    }

    #[test]
    fn iqm_of_whole_and_partial_quarters() {
        assert!((iqm(&[1.0, 2.0, 3.0, 4.0]) - 2.5).abs() < 1e-12);
        // n = 5: the middle 2.5 values — 3 whole, three quarters each of 2 and 4.
        let v = iqm(&[1.0, 2.0, 3.0, 4.0, 100.0]);
        assert!(
            (v - (0.75 * 2.0 + 3.0 + 0.75 * 4.0) / 2.5).abs() < 1e-12,
            "{v}"
        );
    }
}
