//! The forward pass of every model kind: GNN-embedding (the paper's equations 2–6) and the
//! three MLP baselines. Deterministic: fixed summation order, f32 without fused operations,
//! [`crate::math::tanh`] and libm's `sqrtf`, so the same blob and inputs give the same bits
//! on x86-64 and ARM. Allocation-free: all activations live in a caller-owned [`Workspace`].
//!
//! GNN-embedding, with `o` the normalised flat observation split per node
//! ([`crate::graph`]):
//! - `h_i⁰ = o_i`, or `[o_i ; n_i]` with node embeddings (`n_i` node `i`'s learnt row,
//!   which tells the network which joint of which skeleton it reads);
//! - for `t = 1…T`: `h_N(i) = mean_{j ∈ N(i)} h_j^{t−1}` (eq. 2),
//!   `h_i^t = tanh(W_t [h_i^{t−1} ; h_N(i)] + b_t)` (eq. 3, GraphSAGE's update), or with
//!   `update_layers` L > 1 the paper's FeatureUpdate MLP: that layer, then L − 1 tanh
//!   layers `H → H`,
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
    ModelKind, Policy, Role, Tensor, MAX_EMBED, MAX_HIDDEN, MAX_LAYERS, MAX_OBS, MAX_ROUNDS,
    MAX_UPDATE_LAYERS,
};
use crate::graph::{MAX_NODES, NODE_OBS_DIM};

/// Activations of one forward pass. Large (tens of kB): keep it in a `static` or on a
/// generous stack.
#[derive(Clone)]
pub struct Workspace {
    norm: [f32; MAX_OBS],
    /// Node features: round `t` reads `h[(t − 1) % 2]` and writes `h[t % 2]`.
    h: [[[f32; MAX_HIDDEN]; MAX_NODES]; 2],
    /// The neighbour mean of the node being updated.
    agg: [f32; MAX_HIDDEN],
    /// Embedding rows, copied here only when the blob is not 4-byte aligned in memory.
    emb: [[f32; MAX_EMBED]; 2],
    layer_a: [f32; MAX_HIDDEN],
    layer_b: [f32; MAX_HIDDEN],
}

impl Workspace {
    /// A zeroed workspace.
    pub const fn new() -> Self {
        Workspace {
            norm: [0.0; MAX_OBS],
            h: [[[0.0; MAX_HIDDEN]; MAX_NODES]; 2],
            agg: [0.0; MAX_HIDDEN],
            emb: [[0.0; MAX_EMBED]; 2],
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
    /// The blob has no ground estimator.
    NoEstimator,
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
            ForwardError::NoEstimator => write!(f, "the policy has no ground estimator"),
        }
    }
}

/// A dense layer's weight (blocked by four outputs, see FORMAT.md) and bias.
#[derive(Clone, Copy, Default)]
pub(crate) struct Layer<'a> {
    pub(crate) w: Tensor<'a>,
    pub(crate) b: Tensor<'a>,
}

/// The tensors of one forward pass, by role (empty where the blob has none).
#[derive(Default)]
struct Params<'a> {
    mean: Tensor<'a>,
    var: Tensor<'a>,
    robot: Tensor<'a>,
    env: Tensor<'a>,
    /// The robot's graph's node embedding table (empty without).
    node: Tensor<'a>,
    rounds: [Layer<'a>; MAX_ROUNDS],
    /// Each round's feature-update layers after its first.
    update: [[Layer<'a>; MAX_UPDATE_LAYERS - 1]; MAX_ROUNDS],
    mlp: [Layer<'a>; MAX_LAYERS + 1],
    low: Tensor<'a>,
    high: Tensor<'a>,
}

/// Applies `f` to layer `i` of `layers`, if there is one (validated blobs always have it).
fn set<'a>(layers: &mut [Layer<'a>], i: u8, f: impl FnOnce(&mut Layer<'a>)) {
    if let Some(l) = layers.get_mut(i as usize) {
        f(l);
    }
}

/// `out[..rows] = act(W x + b)` for `x` the concatenation of `segs`: sums in input order,
/// starting from the bias ([`crate::kernel::dense4`]).
#[inline]
pub(crate) fn dense(l: &Layer<'_>, rows: usize, segs: &[&[f32]], out: &mut [f32], tanh: bool) {
    let out = &mut out[..rows];
    let cols: usize = segs.iter().map(|s| s.len()).sum();
    let blocks = rows.div_ceil(4);
    let in_place = match (l.w.as_f32s(), l.b.as_f32s()) {
        (Some(w), Some(b)) => match (w.get(..blocks * 4 * cols), b.get(..rows)) {
            (Some(w), Some(b)) => crate::kernel::dense4(w, segs, b, out, tanh),
            _ => false,
        },
        _ => false,
    };
    if !in_place {
        // Unaligned blob: the same sums from the little-endian bytes.
        let wb = l.w.bytes();
        for block in 0..blocks {
            let mut a = [0.0f32; 4];
            for (r, a) in a.iter_mut().enumerate().take(rows - 4 * block) {
                *a = l.b.get(4 * block + r);
            }
            let base = block * cols * 16;
            if let Some(ws) = wb.get(base..base + cols * 16) {
                let x = segs.iter().flat_map(|s| s.iter());
                for (wj, &xj) in ws.chunks_exact(16).zip(x) {
                    a[0] += f32::from_le_bytes([wj[0], wj[1], wj[2], wj[3]]) * xj;
                    a[1] += f32::from_le_bytes([wj[4], wj[5], wj[6], wj[7]]) * xj;
                    a[2] += f32::from_le_bytes([wj[8], wj[9], wj[10], wj[11]]) * xj;
                    a[3] += f32::from_le_bytes([wj[12], wj[13], wj[14], wj[15]]) * xj;
                }
            }
            for (o, &v) in out.iter_mut().skip(4 * block).zip(&a) {
                *o = v;
            }
        }
        if tanh {
            crate::math::tanh_in_place(out);
        }
    }
}

/// `h_N(i)`: the mean of node `i`'s neighbours' features (`h[j][..d]`, summed from zero in
/// edge-list order; a division by one is exact, so it is skipped).
fn aggregate(
    h: &[[f32; MAX_HIDDEN]; MAX_NODES],
    d: usize,
    i: usize,
    edges: &[u8],
    agg: &mut [f32],
) {
    let agg = &mut agg[..d];
    let mut nb = [0u8; MAX_NODES];
    let mut count = 0usize;
    for e in edges.chunks_exact(2) {
        let j = if e[0] as usize == i {
            e[1]
        } else if e[1] as usize == i {
            e[0]
        } else {
            continue;
        };
        if count < MAX_NODES {
            nb[count] = j;
            count += 1;
        }
    }
    match count {
        0 => agg.fill(0.0),
        1 => crate::kernel::mean_of(agg, &h[nb[0] as usize][..d], None),
        2 => crate::kernel::mean_of(agg, &h[nb[0] as usize][..d], Some(&h[nb[1] as usize][..d])),
        _ => {
            let c = count as f32;
            for (k, g) in agg.iter_mut().enumerate() {
                let mut s = 0.0f32;
                for &j in &nb[..count] {
                    s += h[j as usize][k];
                }
                *g = s / c;
            }
        }
    }
}

/// The normaliser: `clamp((x − mean) / sqrt(var + eps), ±clip)`.
#[inline]
pub(crate) fn normalised(x: f32, mean: f32, var: f32, eps: f32, clip: f32) -> f32 {
    ((x - mean) / crate::kernel::sqrt(var + eps)).clamp(-clip, clip)
}

/// Row `row` of an embedding table, in place when the blob is aligned, else copied to `buf`.
pub(crate) fn embedding<'t>(
    e: Tensor<'t>,
    row: u16,
    dim: u16,
    buf: &'t mut [f32; MAX_EMBED],
) -> &'t [f32] {
    let (start, dim) = (row as usize * dim as usize, dim as usize);
    if let Some(r) = e.as_f32s().and_then(|f| f.get(start..start + dim)) {
        return r;
    }
    for (k, o) in buf[..dim].iter_mut().enumerate() {
        *o = e.get(start + k);
    }
    &buf[..dim]
}

/// Number of probe cases [`probe_input`] defines.
pub const PROBE_CASES: usize = 32;

/// Probe case `case` (`< PROBE_CASES`): a raw flat observation written into `obs` (every
/// value, no RNG, so any machine makes the same) and the robot and ground rows to use
/// (`case` modulo the tables' sizes, which the caller takes from the policy). Cases 16 and
/// up are scaled by 4–64 so that normalisation clips and pre-activations reach tanh's clamp:
/// the firmware runs them all at boot and the host checks the bits (`trainer/tests/hil.rs`).
pub fn probe_input(case: usize, obs: &mut [f32], robots: usize, grounds: usize) -> (u16, u16) {
    let scale = if case < 16 {
        1.0
    } else {
        4.0 * (case - 15) as f32
    };
    for (k, o) in obs.iter_mut().enumerate() {
        *o = (((case * 31 + k * 7) % 23) as f32 * 0.173 - 1.9) * scale;
    }
    (
        (case % robots.max(1)) as u16,
        ((case / 2) % grounds.max(1)) as u16,
    )
}

/// Probe case `case` for `policy`: [`probe_input`]'s robot and ground rows, with the raw
/// observation of that robot's graph written into `obs`; returns the rows and the
/// observation's length (of a multi-graph blob, the probed robot's graph's).
pub fn probe_for(policy: &Policy<'_>, case: usize, obs: &mut [f32; MAX_OBS]) -> (u16, u16, usize) {
    let m = &policy.manifest;
    let (robots, grounds) = (m.robots.len(), m.grounds.len());
    let (robot, _) = probe_input(case, &mut [], robots, grounds);
    let len = m
        .graph_of_robot(robot)
        .map_or(m.arch.obs_dim as usize, |v| v.obs_dim)
        .min(MAX_OBS);
    let (robot, ground) = probe_input(case, &mut obs[..len], robots, grounds);
    (robot, ground, len)
}

/// Multiply-accumulates of one forward pass of `policy` (weights × inputs actually used),
/// for its largest graph.
pub fn macs(policy: &Policy<'_>) -> usize {
    (0..policy.manifest.graph_count())
        .map(|g| macs_of_graph(policy, g))
        .max()
        .unwrap_or(0)
}

/// Multiply-accumulates of one forward pass of `policy` for a robot of graph `g` (0 past
/// the last graph).
pub fn macs_of_graph(policy: &Policy<'_>, g: usize) -> usize {
    let m = &policy.manifest;
    let a = &m.arch;
    let Some(view) = m.graph_view(g) else {
        return 0;
    };
    let mut total = 0usize;
    let nodes = view.graph.kinds.len();
    let mut width = match a.model {
        ModelKind::GnnEmbedding => {
            let mut d = a.node_input_dim();
            let h = a.hidden as usize;
            for _ in 0..a.rounds {
                total += nodes * h * (2 * d + (a.update_layers.max(1) as usize - 1) * h);
                d = h;
            }
            2 * a.hidden as usize + a.robot_embed as usize + a.env_embed as usize
        }
        k => {
            view.obs_dim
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
        view.action_dim
    } else {
        1
    };
    let outputs = if a.model == ModelKind::GnnEmbedding {
        1
    } else {
        view.action_dim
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
#[inline]
pub fn forward(
    policy: &Policy<'_>,
    ws: &mut Workspace,
    obs: &[f32],
    robot: u16,
    ground: u16,
    action: &mut [f32],
) -> Result<usize, ForwardError> {
    forward_blended(policy, ws, obs, robot, GroundRow::One(ground), action)
}

/// Which ground embedding the policy reads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GroundRow {
    /// One row.
    One(u16),
    /// `weight × e_from + (1 − weight) × e_to`, in that order of operations: a switch of
    /// ground eased over several control cycles (`weight` falls from 1 toward 0).
    Blend {
        /// The row being left.
        from: u16,
        /// The row being entered.
        to: u16,
        /// `from`'s share, in `[0, 1]` (clamped; NaN reads as 0).
        weight: f32,
    },
}

impl GroundRow {
    /// The row the blend ends on (the only one of [`GroundRow::One`]).
    pub fn target(self) -> u16 {
        match self {
            GroundRow::One(g) | GroundRow::Blend { to: g, .. } => g,
        }
    }
}

/// [`forward`] with the ground embedding given as a [`GroundRow`].
///
/// One function of ~140 lines on purpose: it is the control step, and with its input checks
/// and tensor lookup as helpers the Cortex-M4F firmware ran ~160 more instructions per
/// step (`strider bench firmware`, all three policies).
pub fn forward_blended(
    policy: &Policy<'_>,
    ws: &mut Workspace,
    obs: &[f32],
    robot: u16,
    ground_row: GroundRow,
    action: &mut [f32],
) -> Result<usize, ForwardError> {
    let ground = ground_row.target();
    let m = &policy.manifest;
    let a = &m.arch;
    // The robot's graph: the blob's only one, or (version 3) the one its row names.
    let Some(view) = m.graph_of_robot(robot) else {
        return Err(ForwardError::UnknownRobot(robot));
    };
    let (od, ad, g) = (view.obs_dim, view.action_dim, view.index as u8);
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
    if let GroundRow::Blend { from, .. } = ground_row {
        if a.model.uses_env() && from as usize >= m.grounds.len() {
            return Err(ForwardError::UnknownGround(from));
        }
    }
    // Every tensor, in one pass over the table.
    let mut p = Params::default();
    for (role, t) in policy.tensors() {
        match role {
            Role::ObsMean if g == 0 => p.mean = t,
            Role::ObsVar if g == 0 => p.var = t,
            Role::GraphObsMean(k) if k == g => p.mean = t,
            Role::GraphObsVar(k) if k == g => p.var = t,
            Role::GraphActionLow(k) if k == g => p.low = t,
            Role::GraphActionHigh(k) if k == g => p.high = t,
            Role::RobotEmbedding => p.robot = t,
            Role::EnvEmbedding => p.env = t,
            Role::NodeEmbedding(k) if k == g => p.node = t,
            Role::RoundWeight(r) => set(&mut p.rounds, r, |l| l.w = t),
            Role::RoundBias(r) => set(&mut p.rounds, r, |l| l.b = t),
            Role::LayerWeight(l) => set(&mut p.mlp, l, |x| x.w = t),
            Role::LayerBias(l) => set(&mut p.mlp, l, |x| x.b = t),
            Role::ActionLow if g == 0 => p.low = t,
            Role::ActionHigh if g == 0 => p.high = t,
            Role::RoundLayerWeight(r, k) => {
                if let Some(u) = p.update.get_mut(r as usize) {
                    set(u, k.wrapping_sub(1), |l| l.w = t);
                }
            }
            Role::RoundLayerBias(r, k) => {
                if let Some(u) = p.update.get_mut(r as usize) {
                    set(u, k.wrapping_sub(1), |l| l.b = t);
                }
            }
            // Another graph's normaliser and limits.
            Role::ObsMean
            | Role::ObsVar
            | Role::ActionLow
            | Role::ActionHigh
            | Role::GraphObsMean(_)
            | Role::GraphObsVar(_)
            | Role::GraphActionLow(_)
            | Role::GraphActionHigh(_)
            | Role::NodeEmbedding(_)
            // The ground estimator runs apart (`crate::estimator`).
            | Role::EstimatorWeight(_)
            | Role::EstimatorBias(_) => {}
        }
    }

    // Normalise.
    for (i, n) in ws.norm[..od].iter_mut().enumerate() {
        *n = normalised(obs[i], p.mean.get(i), p.var.get(i), m.obs_eps, m.obs_clip);
    }
    let mlp = &p.mlp;
    let [robot_buf, env_buf] = &mut ws.emb;
    let e_robot: &[f32] = if a.model.uses_robot() {
        embedding(p.robot, robot, a.robot_embed, robot_buf)
    } else {
        &[]
    };
    let e_env: &[f32] = match ground_row {
        _ if !a.model.uses_env() => &[],
        GroundRow::One(g) => embedding(p.env, g, a.env_embed, env_buf),
        GroundRow::Blend { from, to, weight } => {
            // NaN: the row entered.
            let w = if weight.is_nan() {
                0.0
            } else {
                weight.clamp(0.0, 1.0)
            };
            let dim = a.env_embed as usize;
            let (from, to) = (from as usize * dim, to as usize * dim);
            for (k, o) in env_buf[..dim].iter_mut().enumerate() {
                *o = w * p.env.get(from + k) + (1.0 - w) * p.env.get(to + k);
            }
            &env_buf[..dim]
        }
    };
    let (layer_a, layer_b) = (&mut ws.layer_a, &mut ws.layer_b);
    match a.model {
        ModelKind::GnnEmbedding => {
            let graph = view.graph;
            let nodes = graph.kinds.len();
            let h_dim = a.hidden as usize;
            // h⁰ from the node's slots and its embedding row, in h[0]; round t reads
            // h[(t − 1) % 2].
            let ne = a.node_embed as usize;
            for n in 0..nodes {
                for k in 0..ne {
                    ws.h[0][n][NODE_OBS_DIM + k] = p.node.get(n * ne + k);
                }
                for s in 0..NODE_OBS_DIM {
                    let idx = graph
                        .slots
                        .get(n * NODE_OBS_DIM + s)
                        .copied()
                        .unwrap_or(255);
                    ws.h[0][n][s] = if idx == 255 {
                        0.0
                    } else {
                        ws.norm[idx as usize]
                    };
                }
            }
            let mut d = a.node_input_dim();
            let mut cur = 0;
            let update_layers = a.update_layers as usize;
            for round in 0..a.rounds {
                let layer = p.rounds[round as usize];
                let inner = &p.update[round as usize];
                let (first, second) = ws.h.split_at_mut(1);
                let (src, dst) = if cur == 0 {
                    (&first[0], &mut second[0])
                } else {
                    (&second[0], &mut first[0])
                };
                for i in 0..nodes {
                    // [h_i ; mean of neighbours] (eq. 2–3), then L2 normalisation (eq. 4).
                    aggregate(src, d, i, graph.edges, &mut ws.agg);
                    let x: [&[f32]; 2] = [&src[i][..d], &ws.agg[..d]];
                    if update_layers <= 1 {
                        dense(&layer, h_dim, &x, &mut dst[i], true);
                    } else {
                        // The FeatureUpdate MLP: through layer_a / layer_b, the last into h.
                        let (mut from, mut to) = (&mut *layer_a, &mut *layer_b);
                        dense(&layer, h_dim, &x, &mut from[..], true);
                        for (k, l) in inner.iter().enumerate().take(update_layers - 1) {
                            if k + 2 == update_layers {
                                dense(l, h_dim, &[&from[..h_dim]], &mut dst[i], true);
                            } else {
                                dense(l, h_dim, &[&from[..h_dim]], &mut to[..], true);
                                core::mem::swap(&mut from, &mut to);
                            }
                        }
                    }
                    crate::kernel::l2_normalise(&mut dst[i][..h_dim]);
                }
                cur = 1 - cur;
                d = h_dim;
            }
            // Per joint head on [h_i ; h_torso ; e_robot ; e_env].
            let h = &ws.h[cur];
            for (k, slot) in action[..ad].iter_mut().enumerate() {
                let x: [&[f32]; 4] = [&h[k + 1][..h_dim], &h[0][..h_dim], e_robot, e_env];
                let mut out = [0.0f32; 1];
                run_mlp(mlp, &a.layers, &x, layer_a, layer_b, &mut out);
                *slot = out[0];
            }
        }
        _ => {
            let x: [&[f32]; 3] = [&ws.norm[..od], e_robot, e_env];
            run_mlp(mlp, &a.layers, &x, layer_a, layer_b, &mut action[..ad]);
        }
    }
    for (k, v) in action[..ad].iter_mut().enumerate() {
        *v = v.clamp(p.low.get(k), p.high.get(k));
    }
    Ok(ad)
}

/// Tanh hidden layers of widths `hidden`, then a linear output layer into `out`, on the
/// input `x` (segments, concatenated); `a` and `b` hold the hidden activations.
fn run_mlp(
    layers: &[Layer<'_>; MAX_LAYERS + 1],
    hidden: &heapless::Vec<u16, MAX_LAYERS>,
    x: &[&[f32]],
    a: &mut [f32; MAX_HIDDEN],
    b: &mut [f32; MAX_HIDDEN],
    out: &mut [f32],
) {
    let (mut cur, mut prev) = (a, b);
    let mut w_in = 0;
    for (i, &h) in hidden.iter().enumerate() {
        let h = h as usize;
        if i == 0 {
            dense(&layers[i], h, x, &mut cur[..], true);
        } else {
            dense(&layers[i], h, &[&prev[..w_in]], &mut cur[..], true);
        }
        core::mem::swap(&mut cur, &mut prev);
        w_in = h;
    }
    let last = &layers[hidden.len()];
    let rows = out.len();
    if hidden.is_empty() {
        dense(last, rows, x, out, false);
    } else {
        dense(last, rows, &[&prev[..w_in]], out, false);
    }
}
