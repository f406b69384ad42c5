//! Choosing the policy a run exports among its snapshots (a run configured with
//! `snapshots = N` keeps blobs in `RUN/snapshots/`). Each snapshot is evaluated on the
//! run's tasks with episode seeds of its own, disjoint from the ones `strider eval` and the
//! experiments report with, so the reported evaluation of the chosen blob stays unbiased. The best by the mean
//! specialist-normalised score (`min(R / R_specialist, 1.2)` averaged over tasks; the mean
//! return when no specialists are given) is copied to `RUN/selected.blob`, every score to
//! `RUN/selection.json`.

use crate::eval::{evaluate, EVAL_SEED};
use crate::files::{read_blob, write_atomic};
use crate::score::{Specialists, CLIP};
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::{Path, PathBuf};

/// The first episode seed of a selection (episode `k` uses `SELECT_SEED + k`): a million
/// past [`EVAL_SEED`], so no selection episode is a reported one.
pub const SELECT_SEED: u64 = EVAL_SEED + 1_000_000;

/// Which blob of a run an experiment evaluates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Export {
    /// `policy.blob`: the last iteration's.
    #[default]
    Final,
    /// `selected.blob`: the best snapshot ([`select`]).
    Selected,
}

impl Export {
    /// Whether this is the default, the final blob.
    pub fn is_final(&self) -> bool {
        *self == Export::Final
    }

    /// What the evaluated blob is, for a table's header.
    pub fn describe(&self) -> &'static str {
        match self {
            Export::Final => "the final iteration's blob",
            Export::Selected => {
                "the blob of each run's best snapshot on its own tasks (episode seeds apart from the reported ones)"
            }
        }
    }
}

/// Episodes per task and snapshot when none are asked for.
pub const DEFAULT_EPISODES: usize = 5;

/// A run's snapshot directory.
pub fn snapshot_dir(run: &Path) -> PathBuf {
    run.join("snapshots")
}

/// The snapshot file of `iteration`.
pub fn snapshot_path(run: &Path, iteration: u64) -> PathBuf {
    snapshot_dir(run).join(format!("iter-{iteration:06}.blob"))
}

/// Whether iteration `i` of a run of `total` iterations keeps a snapshot when `k` are
/// asked for: every `total / 4 / k`-th iteration over the last quarter, and the last one.
pub fn is_snapshot(i: u64, total: u64, k: usize) -> bool {
    if k == 0 || i == 0 {
        return false;
    }
    let window = total / 4;
    let spacing = (window / k as u64).max(1);
    i == total || (i + window > total && i.is_multiple_of(spacing))
}

/// The run's snapshots, by iteration.
pub fn snapshots(run: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let dir = snapshot_dir(run);
    let entries = std::fs::read_dir(&dir).with_context(|| {
        format!(
            "{}: no snapshots (train with `snapshots = N` in the config)",
            dir.display()
        )
    })?;
    let mut out = Vec::new();
    for e in entries {
        let path = e?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let iteration = name
            .strip_prefix("iter-")
            .and_then(|n| n.strip_suffix(".blob"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(i) = iteration {
            out.push((i, path));
        }
    }
    out.sort();
    if out.is_empty() {
        bail!("{}: no iter-N.blob snapshots", dir.display());
    }
    Ok(out)
}

/// One snapshot's score.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Candidate {
    /// Its training iteration.
    pub iteration: u64,
    /// The mean over tasks of `min(R / R_specialist, 1.2)`, or the mean return.
    pub score: f64,
    /// The mean return over tasks.
    pub mean_return: f64,
}

/// A selection: every candidate and the one chosen (`selected.blob`).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Selection {
    /// What the score is.
    pub criterion: String,
    /// Episodes per task and snapshot.
    pub episodes: usize,
    /// The first episode seed.
    pub seed: u64,
    /// The snapshots, by iteration.
    pub candidates: Vec<Candidate>,
    /// The chosen snapshot's iteration.
    pub selected: u64,
}

/// The run's `selection.json` if it is current: made with `episodes` per task over the
/// snapshots the run holds now, its `selected.blob` written.
pub fn current(run: &Path, episodes: usize) -> Result<Option<Selection>> {
    let snaps = snapshots(run)?;
    let Ok(bytes) = std::fs::read(run.join("selection.json")) else {
        return Ok(None);
    };
    let Ok(s) = serde_json::from_slice::<Selection>(&bytes) else {
        return Ok(None);
    };
    let same = s.episodes == episodes
        && s.candidates
            .iter()
            .map(|c| c.iteration)
            .eq(snaps.iter().map(|(i, _)| *i));
    Ok((same && run.join("selected.blob").exists()).then_some(s))
}

/// Evaluates every snapshot of `run` on `tasks` and writes `selected.blob` and
/// `selection.json`; `specialists` (covering every task) makes the score normalised.
pub fn select(
    run: &Path,
    tasks: &[strider_sim::family::Task],
    specialists: Option<&Specialists>,
    episodes: usize,
    quiet: bool,
) -> Result<Selection> {
    if episodes == 0 {
        bail!("selection needs at least one episode per task");
    }
    if let Some(sp) = specialists {
        if let Some(t) = tasks.iter().find(|t| sp.get(&t.name).is_none()) {
            bail!("no specialist's return for {}", t.name);
        }
    }
    let snaps = snapshots(run)?;
    let mut candidates = Vec::with_capacity(snaps.len());
    for (k, (iteration, path)) in snaps.iter().enumerate() {
        let bytes = read_blob(path)?;
        let policy = crate::files::policy_of(path, &bytes)?;
        let ev = evaluate(&policy, tasks, episodes, SELECT_SEED)?;
        let n = ev.len().max(1) as f64;
        let mean_return = ev.iter().map(|e| e.mean_return).sum::<f64>() / n;
        let score = match specialists {
            Some(sp) => {
                ev.iter()
                    .map(|e| (e.mean_return / sp.get(&e.task).unwrap_or(f64::NAN)).min(CLIP))
                    .sum::<f64>()
                    / n
            }
            None => mean_return,
        };
        if !quiet {
            eprintln!(
                "snapshot {}/{}: iteration {iteration}, score {score:.3}, mean return {mean_return:.1}",
                k + 1,
                snaps.len()
            );
        }
        candidates.push(Candidate {
            iteration: *iteration,
            score,
            mean_return,
        });
    }
    // The best score; among equals the latest, the one training got furthest with.
    let best = candidates
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.score.total_cmp(&b.1.score).then(a.0.cmp(&b.0)))
        .map(|(i, _)| i)
        .unwrap_or(0);
    let selection = Selection {
        criterion: if specialists.is_some() {
            format!("mean over tasks of min(return / specialist's return, {CLIP})")
        } else {
            "mean return over tasks".into()
        },
        episodes,
        seed: SELECT_SEED,
        selected: candidates[best].iteration,
        candidates,
    };
    write_atomic(&run.join("selected.blob"), &read_blob(&snaps[best].1)?)?;
    write_atomic(
        &run.join("selection.json"),
        &serde_json::to_vec_pretty(&json!(selection))?,
    )?;
    Ok(selection)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// About `k` snapshots, all in the last quarter, the last iteration among them.
    #[test]
    fn snapshots_fall_in_the_last_quarter() {
        let at = |total: u64, k: usize| -> Vec<u64> {
            (0..=total).filter(|&i| is_snapshot(i, total, k)).collect()
        };
        let s = at(3907, 8);
        assert_eq!(s.len(), 9, "{s:?}");
        assert!(s.iter().all(|&i| i > 3907 - 976), "{s:?}");
        assert_eq!(s.last(), Some(&3907));
        assert!(at(3907, 0).is_empty());
        assert_eq!(at(1, 8), [1], "a one-iteration run keeps its only blob");
    }
}
