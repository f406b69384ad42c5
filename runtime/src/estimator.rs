//! The ground estimator of a version-5 blob ([`crate::blob::EstimatorSpec`]): it names the
//! ground under the robot from the last control steps, so that a controller told no ground
//! (`protocol::GROUND_ESTIMATE`) picks the ground embedding itself.
//!
//! [`GroundWindow`] keeps the last `window` records in a fixed ring — each the step's
//! normalised observation (graph 0's normaliser, as the forward pass applies it) followed
//! by the action applied before that step — all zeros after [`GroundWindow::clear`], so a
//! window that has not filled yet reads as zero-padded. [`GroundWindow::estimate`] runs
//! the estimator's MLP on the records oldest first, then the robot's embedding row, folds
//! the logits into their running average (the spec's `smoothing`; zeros after a clear) and
//! returns the ground of the largest average (the lowest row on ties). The trainer fits the
//! estimator on exactly [`GroundWindow::write_input`]'s vectors.

use crate::blob::{
    EstimatorSpec, Policy, Role, MAX_ACTIONS, MAX_ESTIMATOR_WINDOW, MAX_GROUNDS, MAX_HIDDEN,
};
use crate::blob::{MAX_EMBED, MAX_ESTIMATOR_LAYERS, MAX_OBS};
use crate::model::{dense, embedding, normalised, ForwardError, Layer};

/// Longest record: an observation and an action.
pub const MAX_RECORD: usize = MAX_OBS + MAX_ACTIONS;

/// The last control steps the estimator reads, and its activations. About 4 kB: keep it
/// beside the controller (in a `static` on a microcontroller).
#[derive(Clone)]
pub struct GroundWindow {
    ring: [f32; MAX_ESTIMATOR_WINDOW * MAX_RECORD],
    /// Records in the ring (the blob's window) and values per record.
    records: usize,
    record: usize,
    /// Index of the oldest record.
    head: usize,
    hidden: [[f32; MAX_HIDDEN]; 2],
    logits: [f32; MAX_GROUNDS],
    /// The running average of the logits.
    average: [f32; MAX_GROUNDS],
}

impl Default for GroundWindow {
    fn default() -> Self {
        Self::new()
    }
}

impl GroundWindow {
    /// An empty window.
    pub const fn new() -> Self {
        GroundWindow {
            ring: [0.0; MAX_ESTIMATOR_WINDOW * MAX_RECORD],
            records: 0,
            record: 0,
            head: 0,
            hidden: [[0.0; MAX_HIDDEN]; 2],
            logits: [0.0; MAX_GROUNDS],
            average: [0.0; MAX_GROUNDS],
        }
    }

    /// Forgets every record (the start of an episode, another task): the window reads as
    /// zeros until it fills again.
    pub fn clear(&mut self) {
        self.ring.fill(0.0);
        self.average.fill(0.0);
        self.head = 0;
    }

    /// Appends the step whose raw flat observation is `obs` (graph 0's layout) and whose
    /// preceding action is `prev_action` (zeros at an episode's first step), dropping the
    /// oldest record. Refuses a policy without an estimator and wrong lengths.
    pub fn push(
        &mut self,
        policy: &Policy<'_>,
        obs: &[f32],
        prev_action: &[f32],
    ) -> Result<(), ForwardError> {
        let m = &policy.manifest;
        let Some(spec) = &m.estimator else {
            return Err(ForwardError::NoEstimator);
        };
        let (od, ad) = (m.arch.obs_dim as usize, m.arch.action_dim as usize);
        if obs.len() != od {
            return Err(ForwardError::ObsLength {
                got: obs.len(),
                want: od,
            });
        }
        if prev_action.len() != ad {
            return Err(ForwardError::ActionBuffer {
                got: prev_action.len(),
                want: ad,
            });
        }
        if let Some(index) = obs.iter().position(|v| !v.is_finite()) {
            return Err(ForwardError::NonFiniteObservation { index });
        }
        let (records, record) = (spec.window as usize, od + ad);
        if (records, record) != (self.records, self.record) {
            // Another blob's shape: start over.
            self.records = records.min(MAX_ESTIMATOR_WINDOW);
            self.record = record.min(MAX_RECORD);
            self.clear();
        }
        let (Some(mean), Some(var)) = (policy.tensor(Role::ObsMean), policy.tensor(Role::ObsVar))
        else {
            return Err(ForwardError::NoEstimator);
        };
        let start = self.head * self.record;
        if let Some(slot) = self.ring.get_mut(start..start + self.record) {
            let (o, a) = slot.split_at_mut(od);
            for (i, (z, &x)) in o.iter_mut().zip(obs).enumerate() {
                *z = normalised(x, mean.get(i), var.get(i), m.obs_eps, m.obs_clip);
            }
            for (z, &x) in a.iter_mut().zip(prev_action) {
                *z = if x.is_finite() { x } else { 0.0 };
            }
        }
        self.head = (self.head + 1) % self.records.max(1);
        Ok(())
    }

    /// The window's records, oldest first, as two slices (the ring's two halves).
    fn halves(&self) -> [&[f32]; 2] {
        halves(&self.ring, self.head, self.records, self.record)
    }

    /// Writes the estimator's input for `robot` into `out` (the records oldest first, then
    /// the robot's embedding row if the model has one); returns its length, 0 if `out` is
    /// short, the robot unknown or the policy has no estimator.
    pub fn write_input(&self, policy: &Policy<'_>, robot: u16, out: &mut [f32]) -> usize {
        let m = &policy.manifest;
        let n = m.estimator_input_len();
        if m.estimator.is_none() || out.len() < n || robot as usize >= m.robots.len().max(1) {
            return 0;
        }
        let mut at = 0;
        let mut buf = [0.0f32; MAX_EMBED];
        let row = robot_row(policy, robot, &mut buf);
        for seg in self.halves().into_iter().chain([row]) {
            if let Some(o) = out.get_mut(at..at + seg.len()) {
                o.copy_from_slice(seg);
            }
            at += seg.len();
        }
        if at == n {
            n
        } else {
            0
        }
    }

    /// The ground row the estimator names for `robot` from the current window; its logits
    /// stay readable in [`GroundWindow::logits`].
    pub fn estimate(&mut self, policy: &Policy<'_>, robot: u16) -> Result<u16, ForwardError> {
        let m = &policy.manifest;
        let Some(spec) = &m.estimator else {
            return Err(ForwardError::NoEstimator);
        };
        if m.arch.model.uses_robot() && robot as usize >= m.robots.len() {
            return Err(ForwardError::UnknownRobot(robot));
        }
        if (spec.window as usize, m.estimator_record_len()) != (self.records, self.record) {
            return Err(ForwardError::ObsLength {
                got: self.records * self.record,
                want: spec.window as usize * m.estimator_record_len(),
            });
        }
        let grounds = m.grounds.len().min(MAX_GROUNDS);
        let mut emb = [0.0f32; MAX_EMBED];
        let row = robot_row(policy, robot, &mut emb);
        let [older, newer] = halves(&self.ring, self.head, self.records, self.record);
        let mut segs: [&[f32]; 3] = [&[]; 3];
        let mut count = 0;
        for s in [older, newer, row] {
            // Empty segments are left out: the kernel wants each to hold a value.
            if let (false, Some(slot)) = (s.is_empty(), segs.get_mut(count)) {
                *slot = s;
                count += 1;
            }
        }
        let segs = segs.get(..count).unwrap_or(&[]);
        let out = run_mlp(policy, spec, grounds, segs, &mut self.hidden);
        let (logits, average) = (&mut self.logits, &mut self.average);
        Ok(fold(
            logits,
            average,
            out.get(..grounds).unwrap_or(&[]),
            spec.smoothing,
        ))
    }

    /// The running average of the logits the last [`GroundWindow::estimate`] chose by.
    pub fn average(&self, policy: &Policy<'_>) -> &[f32] {
        let n = policy.manifest.grounds.len().min(MAX_GROUNDS);
        self.average.get(..n).unwrap_or(&[])
    }

    /// The logits of the last [`GroundWindow::estimate`], one per ground row.
    pub fn logits(&self, policy: &Policy<'_>) -> &[f32] {
        let n = policy.manifest.grounds.len().min(MAX_GROUNDS);
        self.logits.get(..n).unwrap_or(&[])
    }
}

/// Stores `out`'s logits, folds them into the running `average` (the share `smoothing`
/// kept) and returns the row of the largest average (the lowest on ties).
fn fold(logits: &mut [f32], average: &mut [f32], out: &[f32], smoothing: f32) -> u16 {
    let (keep, add) = (smoothing, 1.0 - smoothing);
    let mut best = (0usize, f32::NEG_INFINITY);
    for (g, ((l, m), &v)) in logits
        .iter_mut()
        .zip(average.iter_mut())
        .zip(out)
        .enumerate()
    {
        *l = v;
        *m = keep * *m + add * v;
        if *m > best.1 {
            best = (g, *m);
        }
    }
    best.0 as u16
}

/// The estimator's layers on `segs` (the window's records, then the robot's row): tanh
/// hidden layers, then one logit per ground row, alternating between the two `hidden`
/// buffers; returns the one holding the logits.
fn run_mlp<'h>(
    policy: &Policy<'_>,
    spec: &EstimatorSpec,
    grounds: usize,
    segs: &[&[f32]],
    hidden: &'h mut [[f32; MAX_HIDDEN]; 2],
) -> &'h [f32] {
    let mut layers = [Layer::default(); MAX_ESTIMATOR_LAYERS + 1];
    for (role, t) in policy.tensors() {
        let slot = match role {
            Role::EstimatorWeight(l) => layers.get_mut(l as usize).map(|x| &mut x.w),
            Role::EstimatorBias(l) => layers.get_mut(l as usize).map(|x| &mut x.b),
            _ => None,
        };
        if let Some(slot) = slot {
            *slot = t;
        }
    }
    let layer = |l: usize| layers.get(l).copied().unwrap_or_default();
    let width = |l: usize| spec.hidden.get(l).map_or(grounds, |&h| h as usize);
    let n = spec.hidden.len();
    let [a, b] = hidden;
    let (mut src, mut dst) = (a, b);
    dense(&layer(0), width(0), segs, src, n > 0);
    for l in 1..=n {
        let input = src.get(..width(l - 1)).unwrap_or(&[]);
        dense(&layer(l), width(l), &[input], dst, l < n);
        core::mem::swap(&mut src, &mut dst);
    }
    src
}

/// The records of a ring whose oldest is at `head`, oldest first, as two slices.
fn halves(ring: &[f32], head: usize, records: usize, record: usize) -> [&[f32]; 2] {
    let (split, end) = (head * record, records * record);
    let newer = ring.get(..split).unwrap_or(&[]);
    let older = ring.get(split..end).unwrap_or(&[]);
    [older, newer]
}

/// The robot's embedding row as the estimator reads it (empty if the model has none).
fn robot_row<'t>(policy: &Policy<'t>, robot: u16, buf: &'t mut [f32; MAX_EMBED]) -> &'t [f32] {
    let a = &policy.manifest.arch;
    match (a.model.uses_robot(), policy.tensor(Role::RobotEmbedding)) {
        (true, Some(t)) => embedding(t, robot, a.robot_embed, buf),
        _ => &[],
    }
}

/// Multiply-accumulates of one estimate (0 without an estimator).
pub fn estimator_macs(policy: &Policy<'_>) -> usize {
    let m = &policy.manifest;
    let Some(spec) = &m.estimator else { return 0 };
    let mut width = m.estimator_input_len();
    let mut total = 0;
    for &h in spec
        .hidden
        .iter()
        .chain(core::iter::once(&(m.grounds.len() as u16)))
    {
        total += width * h as usize;
        width = h as usize;
    }
    total
}
