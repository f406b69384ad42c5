//! The policy blob: a compact, versioned, checksummed image of a frozen policy that is read
//! in place (from flash). The byte layout is specified in `runtime/FORMAT.md`.
//!
//! Who validates what: [`Policy::from_bytes`] checks everything — magic, version, declared
//! length, CRC-32, the manifest, capacities, every tensor's shape, bounds, alignment and
//! finiteness — and afterwards the forward pass indexes only what was checked. Nothing here
//! panics on any input; the encoder writes into a caller-supplied buffer and reports a short
//! one as an error.

use crate::graph::{MAX_EDGES, MAX_NODES, NODE_OBS_DIM};
use serde::{Deserialize, Serialize};

/// The four magic bytes that start every blob.
pub const MAGIC: [u8; 4] = *b"STRD";
/// The newest format version this runtime reads and writes. It reads every version from 1
/// up; [`encode`] writes the lowest one that holds the policy (1 unless its feature update
/// has more than one layer or it holds more than one graph), so a version-1 policy's blob is
/// the same bytes as before.
pub const FORMAT_VERSION: u16 = 5;
/// The flash address at which strider's Cortex-M4F firmware (`runtime/firmware`) reads its
/// policy blob, in place; `strider export --format ihex` places the blob there by default.
pub const FIRMWARE_BLOB_ADDRESS: u32 = 0x0010_0000;
/// Size of the fixed header.
pub const HEADER_LEN: usize = 24;
/// The name of a robot or ground table's row for a robot or ground the policy is not told
/// (a policy trained with embedding dropout has one in each table; an ordinary row).
pub const ANY_ROW: &str = "any";
/// Alignment of every tensor (bytes, relative to the blob start).
pub const TENSOR_ALIGN: usize = 16;

/// Widest hidden layer.
pub const MAX_HIDDEN: usize = 128;
/// Most message-passing rounds.
pub const MAX_ROUNDS: usize = 4;
/// Most dense layers in one round's feature update.
pub const MAX_UPDATE_LAYERS: usize = 3;
/// Widest embedding.
pub const MAX_EMBED: usize = 32;
/// Most robots in an embedding table.
pub const MAX_ROBOTS: usize = 64;
/// Most grounds in an embedding table.
pub const MAX_GROUNDS: usize = 16;
/// Most hidden layers of a head or MLP.
pub const MAX_LAYERS: usize = 4;
/// Longest flat observation (torso + 15 hinges).
pub const MAX_OBS: usize = 2 * (MAX_NODES - 1) + 5;
/// Most actions (one per hinge).
pub const MAX_ACTIONS: usize = MAX_NODES - 1;
/// Most tensors in a blob.
pub const MAX_TENSORS: usize = 56;
/// Most robot graphs (skeletons) in one blob (version 3).
pub const MAX_GRAPHS: usize = 4;
/// Most control steps a ground estimator reads (version 5).
pub const MAX_ESTIMATOR_WINDOW: usize = 16;
/// Most hidden layers of a ground estimator (version 5).
pub const MAX_ESTIMATOR_LAYERS: usize = 2;

const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// The CRC-32 (ISO-HDLC, as zlib's `crc32`) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC.checksum(bytes)
}

/// Which network the blob holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelKind {
    /// The paper's GNN-embedding policy.
    GnnEmbedding,
    /// A plain MLP on the flat observation (the PPO baseline).
    Mlp,
    /// An MLP on the observation and the robot embedding (HCP-I style).
    MlpRobotEmbedding,
    /// An MLP on the observation and both embeddings (the paper's "w/o GNN").
    MlpEmbedding,
}

impl ModelKind {
    /// Whether the input carries the robot embedding.
    pub fn uses_robot(self) -> bool {
        !matches!(self, ModelKind::Mlp)
    }
    /// Whether the input carries the ground embedding.
    pub fn uses_env(self) -> bool {
        matches!(self, ModelKind::GnnEmbedding | ModelKind::MlpEmbedding)
    }
}

/// Hidden-layer activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activation {
    /// `tanh` (libm's `tanhf`, identical on every platform).
    Tanh,
}

/// A named entry of an embedding table: row `id` of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Named<'a> {
    /// Stable id (the table row).
    pub id: u16,
    /// Name (e.g. `hopper-03`, `snow`).
    pub name: &'a str,
}

/// What a tensor is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    /// Observation normaliser mean, `[obs_dim]`.
    ObsMean,
    /// Observation normaliser variance, `[obs_dim]`.
    ObsVar,
    /// Robot embedding table, `[robots][robot_embed]`.
    RobotEmbedding,
    /// Ground embedding table, `[grounds][env_embed]`.
    EnvEmbedding,
    /// GNN round `t` feature update weight, `[hidden][2·in_t]` (blocked, see FORMAT.md).
    RoundWeight(u8),
    /// GNN round `t` bias, `[hidden]`.
    RoundBias(u8),
    /// Head / MLP layer `l` weight, `[out][in]` (blocked).
    LayerWeight(u8),
    /// Head / MLP layer `l` bias, `[out]`.
    LayerBias(u8),
    /// Lower action limit, `[action_dim]`.
    ActionLow,
    /// Upper action limit, `[action_dim]`.
    ActionHigh,
    /// GNN round `t`'s feature-update layer `k ≥ 1` weight, `[hidden][hidden]` (blocked;
    /// version 2).
    RoundLayerWeight(u8, u8),
    /// GNN round `t`'s feature-update layer `k ≥ 1` bias, `[hidden]` (version 2).
    RoundLayerBias(u8, u8),
    /// Graph `g ≥ 1`'s observation normaliser mean, `[its obs_dim]` (version 3; graph 0's
    /// is [`Role::ObsMean`]).
    GraphObsMean(u8),
    /// Graph `g ≥ 1`'s observation normaliser variance (version 3).
    GraphObsVar(u8),
    /// Graph `g ≥ 1`'s lower action limit, `[its action_dim]` (version 3).
    GraphActionLow(u8),
    /// Graph `g ≥ 1`'s upper action limit (version 3).
    GraphActionHigh(u8),
    /// Graph `g`'s node embedding table, `[its nodes][node_embed]`: one learnt row per
    /// node, read beside the node's observation slots (version 4).
    NodeEmbedding(u8),
    /// Ground estimator layer `l` weight, `[out][in]` (blocked; version 5).
    EstimatorWeight(u8),
    /// Ground estimator layer `l` bias, `[out]` (version 5).
    EstimatorBias(u8),
}

/// Where a tensor sits and its logical shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorRef {
    /// What it is.
    pub role: Role,
    /// Byte offset from the blob start (a multiple of [`TENSOR_ALIGN`]).
    pub offset: u32,
    /// Logical rows (outputs for weights; 1 for vectors).
    pub rows: u16,
    /// Logical columns (inputs for weights; length for vectors).
    pub cols: u16,
}

impl TensorRef {
    /// Number of f32 stored: weights are padded to whole 4-output blocks.
    pub fn stored_len(&self) -> usize {
        if is_weight(self.role) {
            (self.rows as usize).div_ceil(4) * 4 * self.cols as usize
        } else {
            self.rows as usize * self.cols as usize
        }
    }
}

fn is_weight(r: Role) -> bool {
    matches!(
        r,
        Role::RoundWeight(_)
            | Role::LayerWeight(_)
            | Role::RoundLayerWeight(..)
            | Role::EstimatorWeight(_)
    )
}

/// The robot graph as stored: node kinds (0 torso, 1 joint), edges as node pairs, and each
/// node's observation slots (flat index, or 255 for a zero slot).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GraphSpec<'a> {
    /// One byte per node: 0 torso, 1 joint.
    pub kinds: &'a [u8],
    /// Edges, two node indices each.
    pub edges: &'a [u8],
    /// `NODE_OBS_DIM` bytes per node: the flat observation index of each slot, 255 = zero.
    pub slots: &'a [u8],
}

/// A further robot graph of a version-3 blob (graph `g ≥ 1`): another skeleton the same
/// weights drive, and the control period of its robots.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtraGraph<'a> {
    /// The graph, as [`Manifest::graph`] is stored.
    #[serde(borrow)]
    pub graph: GraphSpec<'a>,
    /// Control period of its robots, µs.
    pub control_period_us: u32,
}

/// One robot graph of a blob with what follows from it: the flat observation and action
/// lengths and the control period of the robots that use it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GraphView<'a> {
    /// Its index: 0 is [`Manifest::graph`], `g ≥ 1` is `extra_graphs[g − 1]`.
    pub index: usize,
    /// The graph.
    pub graph: GraphSpec<'a>,
    /// Flat observation length of its robots.
    pub obs_dim: usize,
    /// Actions (hinges) of its robots.
    pub action_dim: usize,
    /// Control period, µs.
    pub control_period_us: u32,
}

/// The architecture: everything needed to run the network except the tensors.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Architecture {
    /// The network.
    pub model: ModelKind,
    /// Hidden activation.
    pub activation: Activation,
    /// Flat observation length.
    pub obs_dim: u16,
    /// Action length (one per hinge).
    pub action_dim: u16,
    /// GNN feature width `H` (0 for MLPs).
    pub hidden: u16,
    /// GNN rounds `T` (0 for MLPs).
    pub rounds: u8,
    /// Robot embedding width (0 if unused).
    pub robot_embed: u16,
    /// Ground embedding width (0 if unused).
    pub env_embed: u16,
    /// Hidden layer widths of the head (GNN) or of the MLP; the output layer is implied.
    pub layers: heapless::Vec<u16, MAX_LAYERS>,
    /// Dense tanh layers of each round's feature update (eq. 3's MLP, all `hidden` wide):
    /// 1 is GraphSAGE's single layer. Version 1 has no field for it (always 1); version 2
    /// stores it in the manifest's extension, after the manifest ([`ManifestExtension`]).
    #[serde(skip)]
    pub update_layers: u8,
    /// Width of the learnt per-node embedding appended to each node's observation slots
    /// (GNN only; 0: none). Stored in version 4's extension ([`ManifestExtensionV4`]).
    #[serde(skip)]
    pub node_embed: u16,
}

/// What a version-2 manifest section holds after the [`Manifest`] (postcard, in field
/// order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestExtension {
    /// [`Architecture::update_layers`].
    pub update_layers: u8,
}

/// What a version-3 manifest section holds after the [`Manifest`]: version 2's extension,
/// then the further graphs and each robot's graph (postcard, in field order).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestExtensionV3<'a> {
    /// [`Architecture::update_layers`].
    pub update_layers: u8,
    /// [`Manifest::extra_graphs`].
    #[serde(borrow)]
    pub extra_graphs: heapless::Vec<ExtraGraph<'a>, { MAX_GRAPHS - 1 }>,
    /// [`Manifest::robot_graph`].
    pub robot_graph: &'a [u8],
}

/// What a version-4 manifest section holds after the [`Manifest`]: version 3's extension
/// with the node embedding width (the further graphs may be none).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestExtensionV4<'a> {
    /// [`Architecture::update_layers`].
    pub update_layers: u8,
    /// [`Architecture::node_embed`].
    pub node_embed: u16,
    /// [`Manifest::extra_graphs`].
    #[serde(borrow)]
    pub extra_graphs: heapless::Vec<ExtraGraph<'a>, { MAX_GRAPHS - 1 }>,
    /// [`Manifest::robot_graph`] (empty with one graph).
    pub robot_graph: &'a [u8],
}

/// A ground estimator (version 5): an MLP that names the ground under the robot from the
/// last `window` control steps, so that a controller told no ground picks the ground
/// embedding itself. Its input is the window's records, oldest first — each record the
/// step's normalised observation followed by the action applied before it (the
/// controller's previous command; zeros before the first) — then, if the model has one,
/// the robot's embedding row; tanh hidden layers of the widths in `hidden`, then one
/// logit per ground of the embedding table, averaged over time with weight `smoothing`
/// (`m ← smoothing · m + (1 − smoothing) · logits`, from zeros); the estimate is the ground
/// of the largest average. `crate::estimator` runs it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EstimatorSpec {
    /// Control steps in the window (1 to [`MAX_ESTIMATOR_WINDOW`]).
    pub window: u8,
    /// Hidden layer widths (at most [`MAX_ESTIMATOR_LAYERS`]); the output layer is implied.
    pub hidden: heapless::Vec<u16, MAX_ESTIMATOR_LAYERS>,
    /// Weight of the past in the running average of the logits, in [0, 1): 0 names the
    /// ground from the current window alone.
    pub smoothing: f32,
}

/// What a version-5 manifest section holds after the [`Manifest`]: version 4's extension
/// (the node embedding width may be 0), then the ground estimator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestExtensionV5<'a> {
    /// [`Architecture::update_layers`].
    pub update_layers: u8,
    /// [`Architecture::node_embed`] (0: none).
    pub node_embed: u16,
    /// [`Manifest::extra_graphs`].
    #[serde(borrow)]
    pub extra_graphs: heapless::Vec<ExtraGraph<'a>, { MAX_GRAPHS - 1 }>,
    /// [`Manifest::robot_graph`] (empty with one graph).
    pub robot_graph: &'a [u8],
    /// [`Manifest::estimator`].
    pub estimator: EstimatorSpec,
}

impl Architecture {
    /// The width of a GNN node's first-round features: its observation slots, then its
    /// node embedding row.
    pub fn node_input_dim(&self) -> usize {
        NODE_OBS_DIM + self.node_embed as usize
    }

    /// The format version a blob of this architecture is written in.
    pub fn format_version(&self) -> u16 {
        if self.node_embed > 0 {
            4
        } else if self.update_layers > 1 {
            2
        } else {
            1
        }
    }
}

/// Everything in a blob besides the tensor bytes. Serialized with postcard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest<'a> {
    /// The network.
    pub arch: Architecture,
    /// The robot graph.
    #[serde(borrow)]
    pub graph: GraphSpec<'a>,
    /// Robots of the embedding table.
    #[serde(borrow)]
    pub robots: heapless::Vec<Named<'a>, MAX_ROBOTS>,
    /// Grounds of the embedding table.
    #[serde(borrow)]
    pub grounds: heapless::Vec<Named<'a>, MAX_GROUNDS>,
    /// Observation normaliser clip (after standardising).
    pub obs_clip: f32,
    /// Observation normaliser epsilon: `(o − mean) / sqrt(var + eps)`.
    pub obs_eps: f32,
    /// Control period in microseconds.
    pub control_period_us: u32,
    /// Free text (training run, date).
    pub note: &'a str,
    /// The tensors.
    pub tensors: heapless::Vec<TensorRef, MAX_TENSORS>,
    /// Further robot graphs (version 3; empty: one graph, every robot uses `graph`).
    /// Stored in the manifest's extension, after the manifest ([`ManifestExtensionV3`]).
    #[serde(skip)]
    pub extra_graphs: heapless::Vec<ExtraGraph<'a>, { MAX_GRAPHS - 1 }>,
    /// With `extra_graphs`: per robot (embedding row), the index of its graph (0 for
    /// `graph`, `g` for `extra_graphs[g − 1]`).
    #[serde(skip)]
    pub robot_graph: &'a [u8],
    /// The ground estimator, if the blob has one (version 5, stored in the extension
    /// [`ManifestExtensionV5`]).
    #[serde(skip)]
    pub estimator: Option<EstimatorSpec>,
}

impl<'a> Manifest<'a> {
    /// The format version a blob of this manifest is written in: 5 with a ground
    /// estimator, 3 with more than one graph, else the architecture's.
    pub fn format_version(&self) -> u16 {
        if self.estimator.is_some() {
            return 5;
        }
        match self.arch.format_version() {
            4 => 4,
            _ if !self.extra_graphs.is_empty() => 3,
            v => v,
        }
    }

    /// Number of robot graphs.
    pub fn graph_count(&self) -> usize {
        1 + self.extra_graphs.len()
    }

    /// Graph `g` and what follows from it (`None` past the last).
    pub fn graph_view(&self, g: usize) -> Option<GraphView<'a>> {
        if g == 0 {
            return Some(GraphView {
                index: 0,
                graph: self.graph,
                obs_dim: self.arch.obs_dim as usize,
                action_dim: self.arch.action_dim as usize,
                control_period_us: self.control_period_us,
            });
        }
        let extra = self.extra_graphs.get(g - 1)?;
        let joints = extra.graph.kinds.len().saturating_sub(1);
        Some(GraphView {
            index: g,
            graph: extra.graph,
            obs_dim: crate::graph::flat_obs_len(joints),
            action_dim: joints,
            control_period_us: extra.control_period_us,
        })
    }

    /// The graph robot `robot` (an embedding row) is driven with: graph 0 for every robot of
    /// a one-graph blob; `None` for a robot a multi-graph blob does not list.
    pub fn graph_of_robot(&self, robot: u16) -> Option<GraphView<'a>> {
        if self.extra_graphs.is_empty() {
            return self.graph_view(0);
        }
        self.graph_view(*self.robot_graph.get(robot as usize)? as usize)
    }

    /// Values in one record of the ground estimator's window: graph 0's observation and
    /// actions.
    pub fn estimator_record_len(&self) -> usize {
        self.arch.obs_dim as usize + self.arch.action_dim as usize
    }

    /// The ground estimator's input width: its window of records, then the robot
    /// embedding row if the model has one (0 without an estimator).
    pub fn estimator_input_len(&self) -> usize {
        let Some(e) = &self.estimator else { return 0 };
        let robot = if self.arch.model.uses_robot() {
            self.arch.robot_embed as usize
        } else {
            0
        };
        e.window as usize * self.estimator_record_len() + robot
    }
}

/// Why a blob was rejected. Every variant says what to check.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlobError {
    /// Shorter than a header and a CRC.
    Truncated {
        /// Bytes available.
        len: usize,
        /// Bytes needed at least.
        need: usize,
    },
    /// Does not start with `STRD`.
    BadMagic,
    /// A format version this runtime does not read.
    UnsupportedVersion {
        /// Version found.
        found: u16,
    },
    /// The header's total length disagrees with the bytes given.
    LengthMismatch {
        /// Declared.
        declared: usize,
        /// Given.
        actual: usize,
    },
    /// The CRC does not match: corrupt or cut short.
    CrcMismatch {
        /// CRC stored in the blob.
        stored: u32,
        /// CRC computed over the bytes.
        computed: u32,
    },
    /// The header's section offsets are inconsistent.
    BadLayout,
    /// The manifest does not decode.
    Manifest,
    /// A capacity of this runtime is exceeded.
    Capacity {
        /// What.
        what: &'static str,
        /// Found.
        value: usize,
        /// This runtime's maximum.
        max: usize,
    },
    /// The architecture is inconsistent (e.g. a GNN without rounds).
    Architecture {
        /// What is wrong.
        what: &'static str,
    },
    /// A tensor required by the architecture is missing.
    MissingTensor {
        /// Its role.
        role: Role,
    },
    /// A tensor has the wrong shape.
    Shape {
        /// Its role.
        role: Role,
        /// Expected `(rows, cols)`.
        expected: (u16, u16),
        /// Found.
        found: (u16, u16),
    },
    /// A tensor is not aligned or lies outside the data section.
    OutOfBounds {
        /// Its role.
        role: Role,
    },
    /// A tensor holds NaN or ±∞.
    NonFinite {
        /// Its role.
        role: Role,
        /// Index of the first bad value.
        index: usize,
    },
    /// An action's lower limit lies above its upper one.
    ActionLimits {
        /// The lower limits' role.
        role: Role,
        /// Index of the first such action.
        index: usize,
    },
}

impl core::fmt::Display for BlobError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BlobError::Truncated { len, need } => write!(f, "blob truncated: {len} bytes, at least {need} needed — the file was cut short"),
            BlobError::BadMagic => write!(f, "not a strider policy blob (bad magic, expected \"STRD\")"),
            BlobError::UnsupportedVersion { found } => write!(f, "blob format version {found}; this runtime reads versions 1 to {FORMAT_VERSION}"),
            BlobError::LengthMismatch { declared, actual } => write!(f, "blob declares {declared} bytes but {actual} were given — the file was cut short or has trailing data"),
            BlobError::CrcMismatch { stored, computed } => write!(f, "blob CRC mismatch: stored 0x{stored:08x}, computed 0x{computed:08x} — the file is corrupt"),
            BlobError::BadLayout => write!(f, "blob header offsets are inconsistent"),
            BlobError::Manifest => write!(f, "blob manifest does not decode"),
            BlobError::Capacity { what, value, max } => write!(f, "blob needs {value} {what}, this runtime supports at most {max}"),
            BlobError::Architecture { what } => write!(f, "blob architecture is inconsistent: {what}"),
            BlobError::MissingTensor { role } => write!(f, "blob lacks tensor {role:?}"),
            BlobError::Shape { role, expected, found } => write!(f, "tensor {role:?} has shape {found:?}, the architecture needs {expected:?}"),
            BlobError::OutOfBounds { role } => write!(f, "tensor {role:?} is misaligned or outside the data section"),
            BlobError::NonFinite { role, index } => write!(f, "tensor {role:?} holds a non-finite value at index {index}"),
            BlobError::ActionLimits { role, index } => write!(f, "tensor {role:?}: action {index}'s lower limit is above its upper limit"),
        }
    }
}

/// A tensor's f32 values, read little-endian from the blob in place.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tensor<'a> {
    bytes: &'a [u8],
}

impl Tensor<'static> {
    /// A tensor with no values.
    pub const EMPTY: Tensor<'static> = Tensor { bytes: &[] };
}

impl<'a> Tensor<'a> {
    /// Number of stored values.
    pub fn len(&self) -> usize {
        self.bytes.len() / 4
    }
    /// Whether it stores nothing.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }
    /// Value `i` (0.0 past the end — never reached after validation).
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        crate::le::f32_at(self.bytes, 4 * i)
    }
    /// The raw little-endian bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
    /// The values as `f32`s read in place, if the bytes are 4-byte aligned in memory and
    /// this machine is little-endian (a blob in flash or in an allocated buffer is);
    /// `None` otherwise — then read them with [`Tensor::get`] or [`Tensor::bytes`].
    pub fn as_f32s(&self) -> Option<&'a [f32]> {
        if cfg!(target_endian = "little") {
            bytemuck::try_cast_slice(self.bytes).ok()
        } else {
            None
        }
    }
}

/// The tensors an architecture needs, with their logical shapes, in canonical order
/// (the order of the data section).
pub fn required_tensors(
    arch: &Architecture,
    robots: usize,
    grounds: usize,
) -> heapless::Vec<(Role, u16, u16), MAX_TENSORS> {
    let mut v: heapless::Vec<(Role, u16, u16), MAX_TENSORS> = heapless::Vec::new();
    let mut push = |r, rows, cols| {
        let _ = v.push((r, rows, cols));
    };
    push(Role::ObsMean, 1, arch.obs_dim);
    push(Role::ObsVar, 1, arch.obs_dim);
    if arch.model.uses_robot() {
        push(Role::RobotEmbedding, robots as u16, arch.robot_embed);
    }
    if arch.model.uses_env() {
        push(Role::EnvEmbedding, grounds as u16, arch.env_embed);
    }
    let (mut width, outputs) = match arch.model {
        ModelKind::GnnEmbedding => {
            let mut d = arch.node_input_dim() as u16;
            for t in 0..arch.rounds {
                push(Role::RoundWeight(t), arch.hidden, 2 * d);
                push(Role::RoundBias(t), 1, arch.hidden);
                for k in 1..arch.update_layers {
                    push(Role::RoundLayerWeight(t, k), arch.hidden, arch.hidden);
                    push(Role::RoundLayerBias(t, k), 1, arch.hidden);
                }
                d = arch.hidden;
            }
            (2 * arch.hidden + arch.robot_embed + arch.env_embed, 1)
        }
        m => {
            let mut w = arch.obs_dim;
            if m.uses_robot() {
                w += arch.robot_embed;
            }
            if m.uses_env() {
                w += arch.env_embed;
            }
            (w, arch.action_dim)
        }
    };
    let n = arch.layers.len();
    for (l, &h) in arch.layers.iter().enumerate() {
        push(Role::LayerWeight(l as u8), h, width);
        push(Role::LayerBias(l as u8), 1, h);
        width = h;
    }
    push(Role::LayerWeight(n as u8), outputs, width);
    push(Role::LayerBias(n as u8), 1, outputs);
    push(Role::ActionLow, 1, arch.action_dim);
    push(Role::ActionHigh, 1, arch.action_dim);
    v
}

/// Every tensor a manifest needs, in canonical order: [`required_tensors`] of its
/// architecture, then for each further graph `g` (version 3) its normaliser and action
/// limits — `GraphObsMean(g)`, `GraphObsVar(g)` `[its obs_dim]`, `GraphActionLow(g)`,
/// `GraphActionHigh(g)` `[its action_dim]`; then with node embeddings (version 4) each
/// graph's `NodeEmbedding(g)` `[its nodes][node_embed]`, graph 0 first; then with a ground
/// estimator (version 5) `EstimatorWeight(l)`, `EstimatorBias(l)` for each of its layers
/// and its output layer (one logit per ground).
pub fn manifest_tensors(m: &Manifest<'_>) -> heapless::Vec<(Role, u16, u16), MAX_TENSORS> {
    let mut v = required_tensors(&m.arch, m.robots.len(), m.grounds.len());
    for g in 1..m.graph_count() {
        let Some(view) = m.graph_view(g) else { break };
        let (obs, act, g) = (view.obs_dim as u16, view.action_dim as u16, g as u8);
        for t in [
            (Role::GraphObsMean(g), 1, obs),
            (Role::GraphObsVar(g), 1, obs),
            (Role::GraphActionLow(g), 1, act),
            (Role::GraphActionHigh(g), 1, act),
        ] {
            let _ = v.push(t);
        }
    }
    if m.arch.node_embed > 0 {
        for g in 0..m.graph_count() {
            let Some(view) = m.graph_view(g) else { break };
            let nodes = view.graph.kinds.len() as u16;
            let _ = v.push((Role::NodeEmbedding(g as u8), nodes, m.arch.node_embed));
        }
    }
    if let Some(e) = &m.estimator {
        let mut width = m.estimator_input_len() as u16;
        let outputs = m.grounds.len() as u16;
        for (l, &h) in e
            .hidden
            .iter()
            .chain(core::iter::once(&outputs))
            .enumerate()
        {
            let _ = v.push((Role::EstimatorWeight(l as u8), h, width));
            let _ = v.push((Role::EstimatorBias(l as u8), 1, h));
            width = h;
        }
    }
    v
}

/// Checks an architecture and its graph against this runtime's capacities.
pub fn check_architecture(arch: &Architecture, graph: &GraphSpec<'_>) -> Result<(), BlobError> {
    let cap = |what, value: usize, max: usize| {
        if value > max {
            Err(BlobError::Capacity { what, value, max })
        } else {
            Ok(())
        }
    };
    cap("observation values", arch.obs_dim as usize, MAX_OBS)?;
    cap("actions", arch.action_dim as usize, MAX_ACTIONS)?;
    cap("hidden units", arch.hidden as usize, MAX_HIDDEN)?;
    cap("rounds", arch.rounds as usize, MAX_ROUNDS)?;
    cap(
        "feature-update layers",
        arch.update_layers as usize,
        MAX_UPDATE_LAYERS,
    )?;
    if arch.update_layers == 0 || (arch.update_layers > 1 && arch.model != ModelKind::GnnEmbedding)
    {
        return Err(BlobError::Architecture {
            what: "the feature update needs 1 layer or more, and only a GNN has one",
        });
    }
    cap(
        "robot embedding values",
        arch.robot_embed as usize,
        MAX_EMBED,
    )?;
    cap(
        "ground embedding values",
        arch.env_embed as usize,
        MAX_EMBED,
    )?;
    cap("node embedding values", arch.node_embed as usize, MAX_EMBED)?;
    if arch.node_embed > 0 && arch.model != ModelKind::GnnEmbedding {
        return Err(BlobError::Architecture {
            what: "only a GNN has node embeddings",
        });
    }
    for &h in &arch.layers {
        cap("layer units", h as usize, MAX_HIDDEN)?;
        if h == 0 {
            return Err(BlobError::Architecture {
                what: "a layer has no units",
            });
        }
    }
    if arch.action_dim == 0 || arch.obs_dim == 0 {
        return Err(BlobError::Architecture {
            what: "no observation or no action",
        });
    }
    if arch.model.uses_robot() && arch.robot_embed == 0 {
        return Err(BlobError::Architecture {
            what: "the model needs a robot embedding",
        });
    }
    if arch.model.uses_env() && arch.env_embed == 0 {
        return Err(BlobError::Architecture {
            what: "the model needs a ground embedding",
        });
    }
    check_graph(arch, graph, arch.obs_dim as usize, arch.action_dim as usize)
}

/// Checks one robot graph of `arch`'s blob whose robots have `obs_dim` observations and
/// `action_dim` actions.
fn check_graph(
    arch: &Architecture,
    graph: &GraphSpec<'_>,
    obs_dim: usize,
    action_dim: usize,
) -> Result<(), BlobError> {
    let nodes = graph.kinds.len();
    if nodes > MAX_NODES {
        return Err(BlobError::Capacity {
            what: "graph nodes",
            value: nodes,
            max: MAX_NODES,
        });
    }
    if graph.edges.len() / 2 > MAX_EDGES {
        return Err(BlobError::Capacity {
            what: "graph edges",
            value: graph.edges.len() / 2,
            max: MAX_EDGES,
        });
    }
    if graph.edges.len() % 2 != 0 || graph.slots.len() != nodes * NODE_OBS_DIM {
        return Err(BlobError::Architecture {
            what: "graph tables have the wrong lengths",
        });
    }
    if graph.edges.iter().any(|&n| n as usize >= nodes) {
        return Err(BlobError::Architecture {
            what: "an edge names a node that does not exist",
        });
    }
    if graph
        .slots
        .iter()
        .any(|&s| s != 255 && s as usize >= obs_dim)
    {
        return Err(BlobError::Architecture {
            what: "an observation slot is out of range",
        });
    }
    if arch.model == ModelKind::GnnEmbedding {
        if arch.rounds == 0 || arch.hidden == 0 {
            return Err(BlobError::Architecture {
                what: "a GNN needs rounds and hidden units",
            });
        }
        if graph.kinds.first() != Some(&0) || graph.kinds.iter().skip(1).any(|&k| k != 1) {
            return Err(BlobError::Architecture {
                what: "node 0 must be the torso and the others joints",
            });
        }
        if nodes != action_dim + 1 {
            return Err(BlobError::Architecture {
                what: "a GNN needs one joint node per action",
            });
        }
    }
    Ok(())
}

/// Checks a version-3 manifest's further graphs and its robot → graph table (nothing to
/// check without further graphs).
fn check_graphs(m: &Manifest<'_>) -> Result<(), BlobError> {
    if m.extra_graphs.is_empty() {
        return Ok(());
    }
    if m.arch.model != ModelKind::GnnEmbedding {
        return Err(BlobError::Architecture {
            what: "only a GNN drives more than one graph",
        });
    }
    if m.robot_graph.len() != m.robots.len() {
        return Err(BlobError::Architecture {
            what: "the robot → graph table needs one entry per robot",
        });
    }
    if m.robot_graph.iter().any(|&g| g as usize >= m.graph_count()) {
        return Err(BlobError::Architecture {
            what: "a robot names a graph that does not exist",
        });
    }
    for g in 1..m.graph_count() {
        let view = m.graph_view(g).ok_or(BlobError::Manifest)?;
        check_graph(&m.arch, &view.graph, view.obs_dim, view.action_dim)?;
        if view.control_period_us == 0 {
            return Err(BlobError::Architecture {
                what: "the control period is zero",
            });
        }
    }
    Ok(())
}

/// Checks a version-5 manifest's ground estimator (nothing to check without one).
fn check_estimator(m: &Manifest<'_>) -> Result<(), BlobError> {
    let Some(e) = &m.estimator else {
        return Ok(());
    };
    if e.window == 0 || e.window as usize > MAX_ESTIMATOR_WINDOW {
        return Err(BlobError::Capacity {
            what: "ground estimator steps (at least 1)",
            value: e.window as usize,
            max: MAX_ESTIMATOR_WINDOW,
        });
    }
    for &h in &e.hidden {
        if h == 0 || h as usize > MAX_HIDDEN {
            return Err(BlobError::Capacity {
                what: "ground estimator units per layer (at least 1)",
                value: h as usize,
                max: MAX_HIDDEN,
            });
        }
    }
    if !(0.0..1.0).contains(&e.smoothing) {
        return Err(BlobError::Architecture {
            what: "the ground estimator's smoothing must lie in [0, 1)",
        });
    }
    if !m.arch.model.uses_env() {
        return Err(BlobError::Architecture {
            what: "a ground estimator needs a model with a ground embedding",
        });
    }
    if !m.extra_graphs.is_empty() {
        return Err(BlobError::Architecture {
            what: "a ground estimator serves a blob of one robot graph",
        });
    }
    Ok(())
}

/// A validated blob: the manifest and the tensors, borrowed from the bytes.
#[derive(Clone, Debug)]
pub struct Policy<'a> {
    /// The manifest.
    pub manifest: Manifest<'a>,
    bytes: &'a [u8],
    crc: u32,
}

impl<'a> Policy<'a> {
    /// Validates `bytes` completely (see the module doc) and borrows them.
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Policy<'a>, BlobError> {
        let layout = check_header(bytes)?;
        let mbytes = bytes
            .get(HEADER_LEN..layout.manifest_end)
            .ok_or(BlobError::BadLayout)?;
        let (mut manifest, rest): (Manifest<'a>, _) =
            postcard::take_from_bytes(mbytes).map_err(|_| BlobError::Manifest)?;
        manifest.arch.update_layers = match layout.version {
            1 => 1,
            2 => {
                let ext: ManifestExtension =
                    postcard::from_bytes(rest).map_err(|_| BlobError::Manifest)?;
                ext.update_layers
            }
            3 => {
                let ext: ManifestExtensionV3<'a> =
                    postcard::from_bytes(rest).map_err(|_| BlobError::Manifest)?;
                if ext.extra_graphs.is_empty() {
                    return Err(BlobError::Architecture {
                        what: "a version-3 blob holds more than one graph",
                    });
                }
                manifest.extra_graphs = ext.extra_graphs;
                manifest.robot_graph = ext.robot_graph;
                ext.update_layers
            }
            4 => {
                let ext: ManifestExtensionV4<'a> =
                    postcard::from_bytes(rest).map_err(|_| BlobError::Manifest)?;
                if ext.node_embed == 0 {
                    return Err(BlobError::Architecture {
                        what: "a version-4 blob has node embeddings",
                    });
                }
                manifest.arch.node_embed = ext.node_embed;
                manifest.extra_graphs = ext.extra_graphs;
                manifest.robot_graph = ext.robot_graph;
                ext.update_layers
            }
            _ => {
                let ext: ManifestExtensionV5<'a> =
                    postcard::from_bytes(rest).map_err(|_| BlobError::Manifest)?;
                manifest.arch.node_embed = ext.node_embed;
                manifest.extra_graphs = ext.extra_graphs;
                manifest.robot_graph = ext.robot_graph;
                manifest.estimator = Some(ext.estimator);
                ext.update_layers
            }
        };
        check_manifest(&manifest)?;
        let policy = Policy {
            manifest,
            bytes,
            crc: layout.crc,
        };
        policy.check_tensors(layout.data_offset, layout.total)?;
        Ok(policy)
    }

    /// Every tensor the architecture requires is present, of its shape, aligned, inside the
    /// data section and finite; the observation variances are non-negative.
    fn check_tensors(&self, data_offset: usize, total: usize) -> Result<(), BlobError> {
        let required = manifest_tensors(&self.manifest);
        if required.len() != self.manifest.tensors.len() {
            return Err(BlobError::Architecture {
                what: "the tensor table does not match the architecture",
            });
        }
        for (role, rows, cols) in required {
            let t = self
                .tensor_ref(role)
                .ok_or(BlobError::MissingTensor { role })?;
            if (t.rows, t.cols) != (rows, cols) {
                return Err(BlobError::Shape {
                    role,
                    expected: (rows, cols),
                    found: (t.rows, t.cols),
                });
            }
            let start = t.offset as usize;
            let end = start
                .checked_add(4 * t.stored_len())
                .ok_or(BlobError::OutOfBounds { role })?;
            if start % TENSOR_ALIGN != 0 || start < data_offset || end > total - 4 {
                return Err(BlobError::OutOfBounds { role });
            }
            let tensor = self.tensor(role).ok_or(BlobError::OutOfBounds { role })?;
            if let Some(index) = (0..tensor.len()).find(|&i| !tensor.get(i).is_finite()) {
                return Err(BlobError::NonFinite { role, index });
            }
        }
        // Variances must be non-negative for the normaliser's square root.
        for (role, var) in self.tensors() {
            if !matches!(role, Role::ObsVar | Role::GraphObsVar(_)) {
                continue;
            }
            if let Some(index) = (0..var.len()).find(|&i| var.get(i) < 0.0) {
                return Err(BlobError::NonFinite { role, index });
            }
        }
        // The forward pass clamps each action into `[low, high]`.
        for (role, low) in self.tensors() {
            let Some(high_role) = upper_limit_of(role) else {
                continue;
            };
            let high = self
                .tensor(high_role)
                .ok_or(BlobError::MissingTensor { role: high_role })?;
            let n = low.len().min(high.len());
            if let Some(index) = (0..n).find(|&i| low.get(i) > high.get(i)) {
                return Err(BlobError::ActionLimits { role, index });
            }
        }
        Ok(())
    }

    /// The blob's format version (from its header).
    pub fn format_version(&self) -> u16 {
        crate::le::u16_at(self.bytes, 4)
    }

    fn tensor_ref(&self, role: Role) -> Option<&TensorRef> {
        self.manifest.tensors.iter().find(|t| t.role == role)
    }

    /// The tensor with this role.
    pub fn tensor(&self, role: Role) -> Option<Tensor<'a>> {
        let t = self.tensor_ref(role)?;
        let start = t.offset as usize;
        let bytes = self.bytes.get(start..start + 4 * t.stored_len())?;
        Some(Tensor { bytes })
    }

    /// The logical values of the tensor with this role, as [`encode`] takes them (weights
    /// row-major `[out][in]`, unblocked), into `out[..rows·cols]`; returns their number.
    /// `None` without such a tensor or with `out` too short.
    pub fn logical_values(&self, role: Role, out: &mut [f32]) -> Option<usize> {
        let t = *self.tensor_ref(role)?;
        let stored = self.tensor(role)?;
        let (rows, cols) = (t.rows as usize, t.cols as usize);
        let out = out.get_mut(..rows * cols)?;
        for (i, o) in out.iter_mut().enumerate() {
            let at = if is_weight(role) {
                let (r, c) = (i / cols, i % cols);
                (r / 4 * cols + c) * 4 + r % 4
            } else {
                i
            };
            *o = stored.get(at);
        }
        Some(rows * cols)
    }

    /// Every tensor with its role, in the blob's (canonical) order: one pass, for a caller
    /// that needs them all (the forward pass), where [`Policy::tensor`] searches per role.
    pub fn tensors(&self) -> impl Iterator<Item = (Role, Tensor<'a>)> + '_ {
        self.manifest.tensors.iter().filter_map(|t| {
            let start = t.offset as usize;
            let bytes = self.bytes.get(start..start + 4 * t.stored_len())?;
            Some((t.role, Tensor { bytes }))
        })
    }

    /// The blob's CRC-32.
    pub fn crc(&self) -> u32 {
        self.crc
    }

    /// Total blob size in bytes (what it takes in flash).
    pub fn size(&self) -> usize {
        self.bytes.len()
    }

    /// Bytes of tensor data.
    pub fn tensor_bytes(&self) -> usize {
        self.manifest
            .tensors
            .iter()
            .map(|t| 4 * t.stored_len())
            .sum()
    }

    /// Row of a robot by name.
    pub fn robot_id(&self, name: &str) -> Option<u16> {
        self.manifest
            .robots
            .iter()
            .find(|r| r.name == name)
            .map(|r| r.id)
    }

    /// Row of a ground by name.
    pub fn ground_id(&self, name: &str) -> Option<u16> {
        self.manifest
            .grounds
            .iter()
            .find(|g| g.name == name)
            .map(|g| g.id)
    }
}

/// Why encoding failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The output buffer is too small; `need` bytes are required.
    BufferTooSmall {
        /// Bytes needed.
        need: usize,
    },
    /// A tensor value list has the wrong length for its role.
    TensorLength {
        /// Role.
        role: Role,
        /// Expected logical length.
        expected: usize,
        /// Given.
        found: usize,
    },
    /// The architecture or manifest is invalid (the decoder would reject it).
    Invalid(BlobError),
    /// The manifest does not fit the postcard scratch area.
    Manifest,
}

impl core::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            EncodeError::BufferTooSmall { need } => {
                write!(f, "output buffer too small: {need} bytes needed")
            }
            EncodeError::TensorLength {
                role,
                expected,
                found,
            } => write!(
                f,
                "tensor {role:?}: {found} values given, {expected} expected"
            ),
            EncodeError::Invalid(e) => write!(f, "invalid policy: {e}"),
            EncodeError::Manifest => write!(f, "manifest too large"),
        }
    }
}

/// The size of the blob [`encode`] would write for this manifest (its tensor table is
/// ignored and recomputed).
pub fn encoded_len(manifest: &Manifest<'_>) -> Result<usize, EncodeError> {
    let mut scratch = [0u8; 4096];
    layout(&mut manifest.clone(), &mut scratch)
}

fn align(x: usize) -> usize {
    x.div_ceil(TENSOR_ALIGN) * TENSOR_ALIGN
}

/// Fills `m.tensors` with the required tensors laid out from `data_offset`; returns the end
/// of the data section.
fn fill_table(m: &mut Manifest<'_>, data_offset: usize) -> usize {
    let req = manifest_tensors(m);
    m.tensors.clear();
    let mut at = data_offset;
    for &(role, rows, cols) in &req {
        let t = TensorRef {
            role,
            offset: at as u32,
            rows,
            cols,
        };
        at = align(at + 4 * t.stored_len());
        let _ = m.tensors.push(t);
    }
    at
}

/// The manifest section of `m` into `out` (versions 2 and 3: the manifest, then its
/// extension); returns its length.
fn write_manifest(m: &Manifest<'_>, out: &mut [u8]) -> Result<usize, EncodeError> {
    let used = postcard::to_slice(m, out)
        .map_err(|_| EncodeError::Manifest)?
        .len();
    let rest = out.get_mut(used..).ok_or(EncodeError::Manifest)?;
    let more = match m.format_version() {
        1 => return Ok(used),
        2 => postcard::to_slice(
            &ManifestExtension {
                update_layers: m.arch.update_layers,
            },
            rest,
        ),
        5 => postcard::to_slice(
            &ManifestExtensionV5 {
                update_layers: m.arch.update_layers,
                node_embed: m.arch.node_embed,
                extra_graphs: m.extra_graphs.clone(),
                robot_graph: m.robot_graph,
                estimator: m.estimator.clone().unwrap_or(EstimatorSpec {
                    window: 0,
                    hidden: heapless::Vec::new(),
                    smoothing: 0.0,
                }),
            },
            rest,
        ),
        3 => postcard::to_slice(
            &ManifestExtensionV3 {
                update_layers: m.arch.update_layers,
                extra_graphs: m.extra_graphs.clone(),
                robot_graph: m.robot_graph,
            },
            rest,
        ),
        _ => postcard::to_slice(
            &ManifestExtensionV4 {
                update_layers: m.arch.update_layers,
                node_embed: m.arch.node_embed,
                extra_graphs: m.extra_graphs.clone(),
                robot_graph: m.robot_graph,
            },
            rest,
        ),
    }
    .map_err(|_| EncodeError::Manifest)?
    .len();
    Ok(used + more)
}

/// Lays out the tensor table in `m` (the manifest's size depends on the offsets, varints, so
/// iterate to a fixed point); returns the total blob length.
fn layout(m: &mut Manifest<'_>, scratch: &mut [u8]) -> Result<usize, EncodeError> {
    check_architecture(&m.arch, &m.graph).map_err(EncodeError::Invalid)?;
    check_graphs(m).map_err(EncodeError::Invalid)?;
    check_estimator(m).map_err(EncodeError::Invalid)?;
    let mut data_offset = align(HEADER_LEN + 256);
    for _ in 0..8 {
        let end = fill_table(m, data_offset);
        let used = write_manifest(m, scratch)?;
        let want = align(HEADER_LEN + used);
        if want == data_offset {
            return Ok(end + 4);
        }
        data_offset = want;
    }
    Err(EncodeError::Manifest)
}

/// Writes a blob into `out` and returns its length. `values[i]` are the logical values of
/// the i-th tensor of [`required_tensors`] (weights row-major `[out][in]`; they are blocked
/// here). The manifest's tensor table is ignored and recomputed.
pub fn encode(
    manifest: &Manifest<'_>,
    values: &[&[f32]],
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    let mut m = manifest.clone();
    let req = manifest_tensors(&m);
    if values.len() != req.len() {
        return Err(EncodeError::Invalid(BlobError::Architecture {
            what: "one value list per required tensor",
        }));
    }
    for (&(role, rows, cols), v) in req.iter().zip(values) {
        let expected = rows as usize * cols as usize;
        if v.len() != expected {
            return Err(EncodeError::TensorLength {
                role,
                expected,
                found: v.len(),
            });
        }
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(EncodeError::Invalid(BlobError::NonFinite { role, index }));
        }
        let upper = upper_limit_of(role).and_then(|h| req.iter().position(|r| r.0 == h));
        if let Some(high) = upper.and_then(|i| values.get(i)) {
            if let Some(index) = v.iter().zip(high.iter()).position(|(l, h)| l > h) {
                return Err(EncodeError::Invalid(BlobError::ActionLimits {
                    role,
                    index,
                }));
            }
        }
    }
    let mut scratch = [0u8; 4096];
    let total = layout(&mut m, &mut scratch)?;
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall { need: total });
    }
    let Some(out) = out.get_mut(..total) else {
        return Err(EncodeError::BufferTooSmall { need: total });
    };
    out.fill(0);
    let mlen = match out.get_mut(HEADER_LEN..) {
        Some(rest) => write_manifest(&m, rest)?,
        None => return Err(EncodeError::BufferTooSmall { need: total }),
    };
    let data_offset = align(HEADER_LEN + mlen);
    let mut put_bytes = |at: usize, b: &[u8]| {
        if let Some(s) = out.get_mut(at..at + b.len()) {
            s.copy_from_slice(b);
        }
    };
    put_bytes(0, &MAGIC);
    put_bytes(4, &m.format_version().to_le_bytes());
    put_bytes(8, &(mlen as u32).to_le_bytes());
    put_bytes(12, &(data_offset as u32).to_le_bytes());
    put_bytes(16, &(total as u32).to_le_bytes());
    for (t, v) in m.tensors.iter().zip(values) {
        let base = t.offset as usize;
        if is_weight(t.role) {
            let (rows, cols) = (t.rows as usize, t.cols as usize);
            for (i, &x) in v.iter().enumerate().take(rows * cols) {
                let (r, c) = (i / cols, i % cols);
                let at = base + 4 * ((r / 4 * cols + c) * 4 + r % 4);
                put_bytes(at, &x.to_le_bytes());
            }
        } else {
            for (i, &x) in v.iter().enumerate() {
                put_bytes(base + 4 * i, &x.to_le_bytes());
            }
        }
    }
    let crc = crc32(out.get(..total - 4).unwrap_or(&[]));
    if let Some(s) = out.get_mut(total - 4..total) {
        s.copy_from_slice(&crc.to_le_bytes());
    }
    Ok(total)
}

/// The upper action limits that pair with `role`, if `role` is a lower one.
fn upper_limit_of(role: Role) -> Option<Role> {
    match role {
        Role::ActionLow => Some(Role::ActionHigh),
        Role::GraphActionLow(g) => Some(Role::GraphActionHigh(g)),
        _ => None,
    }
}

/// Where a blob's parts lie, from its validated header.
struct Layout {
    version: u16,
    manifest_end: usize,
    data_offset: usize,
    total: usize,
    crc: u32,
}

/// The header's magic, version, lengths, offsets and the CRC over the whole blob.
fn check_header(bytes: &[u8]) -> Result<Layout, BlobError> {
    let need = HEADER_LEN + 4;
    if bytes.len() < need {
        return Err(BlobError::Truncated {
            len: bytes.len(),
            need,
        });
    }
    if bytes.get(0..4) != Some(&MAGIC[..]) {
        return Err(BlobError::BadMagic);
    }
    let version = crate::le::u16_at(bytes, 4);
    if version == 0 || version > FORMAT_VERSION {
        return Err(BlobError::UnsupportedVersion { found: version });
    }
    let manifest_len = crate::le::u32_at(bytes, 8) as usize;
    let data_offset = crate::le::u32_at(bytes, 12) as usize;
    let total = crate::le::u32_at(bytes, 16) as usize;
    if total != bytes.len() {
        return Err(BlobError::LengthMismatch {
            declared: total,
            actual: bytes.len(),
        });
    }
    let body = bytes.get(..total - 4).ok_or(BlobError::BadLayout)?;
    let stored = crate::le::u32_at(bytes, total - 4);
    let computed = crc32(body);
    if stored != computed {
        return Err(BlobError::CrcMismatch { stored, computed });
    }
    let manifest_end = HEADER_LEN
        .checked_add(manifest_len)
        .ok_or(BlobError::BadLayout)?;
    if manifest_end > data_offset || data_offset > total - 4 || data_offset % TENSOR_ALIGN != 0 {
        return Err(BlobError::BadLayout);
    }
    Ok(Layout {
        version,
        manifest_end,
        data_offset,
        total,
        crc: stored,
    })
}

/// The manifest's architecture, graph, embedding tables, normaliser and control period.
fn check_manifest(manifest: &Manifest<'_>) -> Result<(), BlobError> {
    let arch = &manifest.arch;
    check_architecture(arch, &manifest.graph)?;
    check_graphs(manifest)?;
    check_estimator(manifest)?;
    for (list, what, max) in [
        (manifest.robots.len(), "robots", MAX_ROBOTS),
        (manifest.grounds.len(), "grounds", MAX_GROUNDS),
    ] {
        if list == 0
            && ((what == "robots" && arch.model.uses_robot())
                || (what == "grounds" && arch.model.uses_env()))
        {
            return Err(BlobError::Architecture {
                what: "an embedding table has no entries",
            });
        }
        if list > max {
            return Err(BlobError::Capacity {
                what,
                value: list,
                max,
            });
        }
    }
    for (i, r) in manifest.robots.iter().enumerate() {
        if r.id as usize != i {
            return Err(BlobError::Architecture {
                what: "robot ids must be 0, 1, … in order",
            });
        }
    }
    for (i, g) in manifest.grounds.iter().enumerate() {
        if g.id as usize != i {
            return Err(BlobError::Architecture {
                what: "ground ids must be 0, 1, … in order",
            });
        }
    }
    if !(manifest.obs_clip > 0.0
        && manifest.obs_eps >= 0.0
        && manifest.obs_clip.is_finite()
        && manifest.obs_eps.is_finite())
    {
        return Err(BlobError::Architecture {
            what: "observation clip must be > 0 and eps ≥ 0",
        });
    }
    if manifest.control_period_us == 0 {
        return Err(BlobError::Architecture {
            what: "the control period is zero",
        });
    }
    Ok(())
}
