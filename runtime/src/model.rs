//! The forward pass of every model kind: GNN-embedding (the paper's equations 2–6) and the
//! three MLP baselines. Deterministic: fixed summation order, f32 without fused operations,
//! [`crate::math::tanh`] and libm's `sqrtf`, so the same blob and inputs give the same bits
//! on x86-64 and ARM. Allocation-free: all activations live in a caller-owned [`Workspace`].
//!
//! GNN-embedding, with `o` the normalised flat observation split per node
//! ([`crate::graph`]):
//! - `h_i⁰ = o_i`;
//! - for `t = 1…T`: `h_N(i) = mean_{j ∈ N(i)} h_j^{t−1}` (eq. 2),
//!   `h_i^t = tanh(W_t [h_i^{t−1} ; h_N(i)] + b_t)` (eq. 3, GraphSAGE's update),
//!   `h_i^t ← h_i^t / ‖h_i^t‖₂` (eq. 4);
//! - per joint node `i`: `a_i = MLP([h_i^T ; h_torso^T ; e_robot ; e_env])` (eq. 5), tanh
//!   hidden layers and a linear output, then `a = a_1 ⊕ … ⊕ a_J` (eq. 6), clamped to the
//!   action limits.
//!
//! The MLPs take `[o ; e_robot? ; e_env?]` and output all actions at once.
//!
//! Indexing in this module is bounded by the architecture, which `Policy::from_bytes`
//! checked against the capacities that size every buffer here (and `forward` checks the
//! caller's slices first); the property tests drive it with random valid blobs and inputs.
#![allow(clippy::indexing_slicing)]

use crate::blob::{
    ModelKind, Policy, Role, Tensor, MAX_ACTIONS, MAX_HIDDEN, MAX_INPUT, MAX_LAYERS, MAX_OBS,
};
use crate::graph::{MAX_NODES, NODE_OBS_DIM};

/// Activations of one forward pass. Large (tens of kB): keep it in a `static` or on a
/// generous stack.
#[derive(Clone)]
pub struct Workspace {
    norm: [f32; MAX_OBS],
    h: [[f32; MAX_HIDDEN]; MAX_NODES],
    h_next: [[f32; MAX_HIDDEN]; MAX_NODES],
    input: [f32; MAX_INPUT],
    layer_a: [f32; MAX_HIDDEN],
    layer_b: [f32; MAX_HIDDEN],
}

impl Workspace {
    /// A zeroed workspace.
    pub const fn new() -> Self {
        Workspace {
            norm: [0.0; MAX_OBS],
            h: [[0.0; MAX_HIDDEN]; MAX_NODES],
            h_next: [[0.0; MAX_HIDDEN]; MAX_NODES],
            input: [0.0; MAX_INPUT],
            layer_a: [0.0; MAX_HIDDEN],
            layer_b: [0.0; MAX_HIDDEN],
        }
    }
}

impl Default for Workspace {
    fn default() -> Self {
        Self::new()
    }
}

/// Why a forward pass was refused (the policy itself was validated at load).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ForwardError {
    /// The observation has the wrong length.
    ObsLength {
        /// Given.
        got: usize,
        /// The blob's.
        want: usize,
    },
    /// The action buffer is shorter than the action dimension.
    ActionBuffer {
        /// Given.
        got: usize,
        /// Needed.
        want: usize,
    },
    /// The robot id is not in the blob's table.
    UnknownRobot(u16),
    /// The ground id is not in the blob's table.
    UnknownGround(u16),
    /// An observation value is NaN or infinite.
    NonFiniteObservation {
        /// Index.
        index: usize,
    },
}

impl core::fmt::Display for ForwardError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ForwardError::ObsLength { got, want } => {
                write!(f, "observation has {got} values, the policy takes {want}")
            }
            ForwardError::ActionBuffer { got, want } => {
                write!(f, "action buffer holds {got}, the policy writes {want}")
            }
            ForwardError::UnknownRobot(r) => write!(f, "robot id {r} is not in the policy's table"),
            ForwardError::UnknownGround(g) => {
                write!(f, "ground id {g} is not in the policy's table")
            }
            ForwardError::NonFiniteObservation { index } => {
                write!(f, "observation value {index} is not finite")
            }
        }
    }
}

/// `out = act(W x + b)`, W blocked by four outputs (see FORMAT.md). Sums in input order,
/// starting from the bias.
#[inline]
fn dense(w: &Tensor<'_>, b: &Tensor<'_>, rows: usize, x: &[f32], out: &mut [f32], tanh: bool) {
    let cols = x.len();
    let blocks = rows.div_ceil(4);
    // Rows ≤ MAX_HIDDEN (validated at load), padded to whole blocks.
    let mut acc = [0.0f32; MAX_HIDDEN];
    let acc = &mut acc[..4 * blocks];
    match b.as_f32s().and_then(|bf| bf.get(..rows)) {
        Some(bf) => acc[..rows].copy_from_slice(bf),
        None => {
            for (r, a) in acc.iter_mut().enumerate().take(rows) {
                *a = b.get(r);
            }
        }
    }
    match w.as_f32s().and_then(|wf| wf.get(..blocks * cols * 4)) {
        Some(wf) => crate::kernel::dense4(wf, x, acc),
        None => {
            // Unaligned blob: the same sums from the little-endian bytes.
            let wb = w.bytes();
            for (block, a) in acc.chunks_exact_mut(4).enumerate() {
                let base = block * cols * 16;
                if let Some(ws) = wb.get(base..base + cols * 16) {
                    for (wj, &xj) in ws.chunks_exact(16).zip(x) {
                        a[0] += f32::from_le_bytes([wj[0], wj[1], wj[2], wj[3]]) * xj;
                        a[1] += f32::from_le_bytes([wj[4], wj[5], wj[6], wj[7]]) * xj;
                        a[2] += f32::from_le_bytes([wj[8], wj[9], wj[10], wj[11]]) * xj;
                        a[3] += f32::from_le_bytes([wj[12], wj[13], wj[14], wj[15]]) * xj;
                    }
                }
            }
        }
    }
    let (out, acc) = (&mut out[..rows], &acc[..rows]);
    if tanh {
        crate::math::tanh_into(acc, out);
    } else {
        out.copy_from_slice(acc);
    }
}

/// Multiply-accumulates of one forward pass of `policy` (weights × inputs actually used).
pub fn macs(policy: &Policy<'_>) -> usize {
    let m = &policy.manifest;
    let a = &m.arch;
    let mut total = 0usize;
    let nodes = m.graph.kinds.len();
    let mut width = match a.model {
        ModelKind::GnnEmbedding => {
            let mut d = NODE_OBS_DIM;
            for _ in 0..a.rounds {
                total += nodes * (a.hidden as usize) * 2 * d;
                d = a.hidden as usize;
            }
            2 * a.hidden as usize + a.robot_embed as usize + a.env_embed as usize
        }
        k => {
            a.obs_dim as usize
                + if k.uses_robot() {
                    a.robot_embed as usize
                } else {
                    0
                }
                + if k.uses_env() {
                    a.env_embed as usize
                } else {
                    0
                }
        }
    };
    let heads = if a.model == ModelKind::GnnEmbedding {
        a.action_dim as usize
    } else {
        1
    };
    let outputs = if a.model == ModelKind::GnnEmbedding {
        1
    } else {
        a.action_dim as usize
    };
    let mut head = 0;
    for &h in &a.layers {
        head += width * h as usize;
        width = h as usize;
    }
    head += width * outputs;
    total + heads * head
}

/// Runs the policy: `obs` is the raw flat observation (`[z, pitch, q…, vx, vz, ω, q̇…]`),
/// `robot`/`ground` the embedding rows; writes `action_dim` clamped actions into `action`.
pub fn forward(
    policy: &Policy<'_>,
    ws: &mut Workspace,
    obs: &[f32],
    robot: u16,
    ground: u16,
    action: &mut [f32],
) -> Result<usize, ForwardError> {
    let m = &policy.manifest;
    let a = &m.arch;
    let (od, ad) = (a.obs_dim as usize, a.action_dim as usize);
    if obs.len() != od {
        return Err(ForwardError::ObsLength {
            got: obs.len(),
            want: od,
        });
    }
    if action.len() < ad {
        return Err(ForwardError::ActionBuffer {
            got: action.len(),
            want: ad,
        });
    }
    if let Some(index) = obs.iter().position(|v| !v.is_finite()) {
        return Err(ForwardError::NonFiniteObservation { index });
    }
    if a.model.uses_robot() && robot as usize >= m.robots.len() {
        return Err(ForwardError::UnknownRobot(robot));
    }
    if a.model.uses_env() && ground as usize >= m.grounds.len() {
        return Err(ForwardError::UnknownGround(ground));
    }
    let t = |r: Role| policy.tensor(r).unwrap_or(Tensor::EMPTY);

    // Normalise.
    let (mean, var) = (t(Role::ObsMean), t(Role::ObsVar));
    for (i, n) in ws.norm[..od].iter_mut().enumerate() {
        let z = (obs[i] - mean.get(i)) / libm::sqrtf(var.get(i) + m.obs_eps);
        *n = z.clamp(-m.obs_clip, m.obs_clip);
    }
    let emb = |role: Role, row: u16, dim: u16, out: &mut [f32]| {
        let e = t(role);
        for (k, o) in out[..dim as usize].iter_mut().enumerate() {
            *o = e.get(row as usize * dim as usize + k);
        }
    };
    let layers = a.layers.len();
    match a.model {
        ModelKind::GnnEmbedding => {
            let nodes = m.graph.kinds.len();
            let h_dim = a.hidden as usize;
            // h⁰ from the node's slots.
            for n in 0..nodes {
                for s in 0..NODE_OBS_DIM {
                    let idx = m
                        .graph
                        .slots
                        .get(n * NODE_OBS_DIM + s)
                        .copied()
                        .unwrap_or(255);
                    ws.h[n][s] = if idx == 255 {
                        0.0
                    } else {
                        ws.norm[idx as usize]
                    };
                }
            }
            let mut d = NODE_OBS_DIM;
            for round in 0..a.rounds {
                let (w, b) = (t(Role::RoundWeight(round)), t(Role::RoundBias(round)));
                for i in 0..nodes {
                    // [h_i ; mean of neighbours], neighbours in edge-list order.
                    let (own, agg) = ws.input[..2 * d].split_at_mut(d);
                    own.copy_from_slice(&ws.h[i][..d]);
                    agg.fill(0.0);
                    let mut count = 0u32;
                    for e in m.graph.edges.chunks_exact(2) {
                        let j = if e[0] as usize == i {
                            e[1]
                        } else if e[1] as usize == i {
                            e[0]
                        } else {
                            continue;
                        } as usize;
                        for (g, v) in agg.iter_mut().zip(&ws.h[j][..d]) {
                            *g += *v;
                        }
                        count += 1;
                    }
                    // (A division by one is exact: skipped.)
                    if count > 1 {
                        let c = count as f32;
                        agg.iter_mut().for_each(|g| *g /= c);
                    }
                    dense(
                        &w,
                        &b,
                        h_dim,
                        &ws.input[..2 * d],
                        &mut ws.h_next[i][..h_dim],
                        true,
                    );
                    // L2 normalisation.
                    let norm2: f32 = ws.h_next[i][..h_dim].iter().fold(0.0, |s, v| s + v * v);
                    let norm = libm::sqrtf(norm2).max(1e-12);
                    ws.h_next[i][..h_dim].iter_mut().for_each(|v| *v /= norm);
                }
                for i in 0..nodes {
                    let (src, dst) = (&ws.h_next[i][..h_dim], &mut ws.h[i]);
                    dst[..h_dim].copy_from_slice(src);
                }
                d = h_dim;
            }
            // Per joint head on [h_i ; h_torso ; e_robot ; e_env].
            let (re, ee) = (a.robot_embed as usize, a.env_embed as usize);
            for (k, slot) in action[..ad].iter_mut().enumerate() {
                let x = &mut ws.input;
                x[..h_dim].copy_from_slice(&ws.h[k + 1][..h_dim]);
                x[h_dim..2 * h_dim].copy_from_slice(&ws.h[0][..h_dim]);
                emb(
                    Role::RobotEmbedding,
                    robot,
                    a.robot_embed,
                    &mut x[2 * h_dim..],
                );
                emb(
                    Role::EnvEmbedding,
                    ground,
                    a.env_embed,
                    &mut x[2 * h_dim + re..],
                );
                let width = 2 * h_dim + re + ee;
                *slot = run_mlp(policy, ws_layers(ws, width), width, &a.layers, 1)[0];
            }
            let _ = layers;
        }
        kind => {
            let x = &mut ws.input;
            x[..od].copy_from_slice(&ws.norm[..od]);
            let mut width = od;
            if kind.uses_robot() {
                emb(Role::RobotEmbedding, robot, a.robot_embed, &mut x[width..]);
                width += a.robot_embed as usize;
            }
            if kind.uses_env() {
                emb(Role::EnvEmbedding, ground, a.env_embed, &mut x[width..]);
                width += a.env_embed as usize;
            }
            let out = run_mlp(policy, ws_layers(ws, width), width, &a.layers, ad);
            action[..ad].copy_from_slice(&out[..ad]);
        }
    }
    let (lo, hi) = (t(Role::ActionLow), t(Role::ActionHigh));
    for (k, v) in action[..ad].iter_mut().enumerate() {
        *v = v.clamp(lo.get(k), hi.get(k));
    }
    Ok(ad)
}

/// The buffers an MLP pass uses: the input and two ping-pong layers.
struct Layers<'w> {
    input: &'w [f32],
    a: &'w mut [f32; MAX_HIDDEN],
    b: &'w mut [f32; MAX_HIDDEN],
}

fn ws_layers(ws: &mut Workspace, width: usize) -> Layers<'_> {
    Layers {
        input: &ws.input[..width],
        a: &mut ws.layer_a,
        b: &mut ws.layer_b,
    }
}

/// Tanh hidden layers then a linear output layer of `outputs` units; returns the outputs.
fn run_mlp<'w>(
    policy: &Policy<'_>,
    l: Layers<'w>,
    width: usize,
    hidden: &heapless::Vec<u16, MAX_LAYERS>,
    outputs: usize,
) -> [f32; MAX_ACTIONS] {
    let t = |r: Role| policy.tensor(r).unwrap_or(Tensor::EMPTY);
    let mut out = [0.0f32; MAX_ACTIONS];
    let (mut cur, mut nxt) = (l.a, l.b);
    let mut w_in = width;
    for (i, &h) in hidden.iter().enumerate() {
        let h = h as usize;
        let li = i as u8;
        if i == 0 {
            dense(
                &t(Role::LayerWeight(li)),
                &t(Role::LayerBias(li)),
                h,
                l.input,
                &mut cur[..h],
                true,
            );
        } else {
            dense(
                &t(Role::LayerWeight(li)),
                &t(Role::LayerBias(li)),
                h,
                &nxt[..w_in],
                &mut cur[..h],
                true,
            );
        }
        core::mem::swap(&mut cur, &mut nxt);
        w_in = h;
    }
    let li = hidden.len() as u8;
    let input: &[f32] = if hidden.is_empty() {
        l.input
    } else {
        &nxt[..w_in]
    };
    dense(
        &t(Role::LayerWeight(li)),
        &t(Role::LayerBias(li)),
        outputs,
        input,
        &mut out[..outputs],
        false,
    );
    out
}
