//! A run's checkpoint (`checkpoint.json`: the learner, every world's episode state, the
//! last returns; a run of several skeletons adds each further skeleton's), written
//! atomically with the run's `policy.blob` and curves, and read back to resume or export.

use crate::files::write_atomic;
use crate::ppo::{Learner, SharedPpo};
use crate::train::Setup;
use anyhow::{bail, Context, Result};
use std::path::Path;

/// Everything a resumed run needs, written atomically into `checkpoint.json`.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct Checkpoint {
    /// The learner (parameters, Adam, normalisers, counters) of the first skeleton, which
    /// holds the shared parameters and Adam state.
    pub learner: Learner,
    /// Each world's episode index and actions since its reset.
    pub worlds: Vec<strider_sim::batch::WorldSnapshot>,
    /// Last known mean return per task (the metrics' columns); a task with no finished
    /// episode yet is NaN here, `null` in the file.
    #[serde(deserialize_with = "nan_for_null")]
    pub last_returns: Vec<f64>,
    /// A run of several skeletons: each further skeleton's learner (its parameters and
    /// Adam moments left empty: they are `learner`'s) and worlds.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub skeletons: Vec<SkeletonState>,
}

/// JSON has no NaN (serde_json writes `null`): reads `null` back as NaN.
fn nan_for_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = serde::Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

/// A further skeleton's part of a checkpoint.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct SkeletonState {
    /// Its learner: normalisers, reward scale, counters (no parameters).
    pub learner: Learner,
    /// Its worlds.
    pub worlds: Vec<strider_sim::batch::WorldSnapshot>,
}

impl Checkpoint {
    /// Each skeleton's observation normaliser, clipping at `clip`.
    pub fn normalisers(&self, clip: f64) -> Vec<crate::model::ObsNorm> {
        std::iter::once(&self.learner)
            .chain(self.skeletons.iter().map(|s| &s.learner))
            .map(|l| l.obs_stat.normaliser(clip))
            .collect()
    }
}

/// Writes `out/checkpoint.json`, then `out/policy.blob` (carrying `note`), then
/// `out/curves.png` from the run's metrics (titled `title`; a plot that cannot be drawn is
/// a warning, not an error). Returns the blob's bytes.
pub fn save(
    out: &Path,
    shared: &SharedPpo,
    setup: &Setup,
    last_returns: &[f64],
    note: &str,
    title: &str,
) -> Result<Vec<u8>> {
    let fresh = shared.learner();
    let mut learner = shared.parts[0].learner.clone();
    learner.params.clone_from(&fresh.params);
    learner.m.clone_from(&fresh.m);
    learner.v.clone_from(&fresh.v);
    learner.t = fresh.t;
    let skeletons = shared.parts[1..]
        .iter()
        .map(|p| SkeletonState {
            learner: Learner {
                params: Vec::new(),
                m: Vec::new(),
                v: Vec::new(),
                ..p.learner.clone()
            },
            worlds: p.batch.snapshot(),
        })
        .collect();
    let ck = Checkpoint {
        learner,
        worlds: shared.parts[0].batch.snapshot(),
        last_returns: last_returns.to_vec(),
        skeletons,
    };
    write_atomic(&out.join("checkpoint.json"), &serde_json::to_vec(&ck)?)?;
    let norms: Vec<_> = shared.parts.iter().map(|p| p.obs_norm()).collect();
    let blob = setup.export(&fresh.params, &norms, note)?;
    write_atomic(&out.join("policy.blob"), &blob)?;
    // The plot is a convenience: a missing font must not stop a training run.
    if let Err(e) = crate::plot::write_curves(out, title) {
        eprintln!("warning: curves.png not written: {e:#}");
    }
    Ok(blob)
}

/// Restores `shared` from `ck` (read from `path`); returns the last returns per task.
pub fn restore(path: &Path, ck: Checkpoint, shared: &mut SharedPpo) -> Result<Vec<f64>> {
    let mismatch = || anyhow::anyhow!("{}: does not match the run's configuration", path.display());
    if ck.skeletons.len() + 1 != shared.parts.len()
        || ck.learner.params.len() != shared.parts[0].model.layout.len
    {
        return Err(mismatch());
    }
    let states = std::iter::once((ck.learner, ck.worlds))
        .chain(ck.skeletons.into_iter().map(|s| (s.learner, s.worlds)));
    for (part, (learner, worlds)) in shared.parts.iter_mut().zip(states) {
        if learner.obs_stat.mean.len() != part.model.spec.obs_dim() {
            return Err(mismatch());
        }
        part.batch
            .restore(&worlds)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        part.learner = learner;
    }
    shared.share_from_first();
    Ok(ck.last_returns)
}

/// The policy blob of a checkpoint of the run `setup` resolves (carrying `note`).
pub fn blob_of(ck: &Checkpoint, setup: &Setup, obs_clip: f64, note: &str) -> Result<Vec<u8>> {
    if ck.learner.params.len() != setup.model().layout.len
        || ck.skeletons.len() + 1 != setup.skeletons.len()
    {
        bail!(
            "the checkpoint ({} parameters, {} skeletons) is not of the config's model ({} parameters, {} skeletons)",
            ck.learner.params.len(),
            ck.skeletons.len() + 1,
            setup.model().layout.len,
            setup.skeletons.len()
        );
    }
    setup.export(&ck.learner.params, &ck.normalisers(obs_clip), note)
}

/// Reads a checkpoint file.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a strider checkpoint", path.display()))
}
