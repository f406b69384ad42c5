//! The trainer's networks: GNN-embedding and the MLP baselines, as policy (Gaussian mean +
//! state-independent log-std) and value, batched, with forward and backward passes built
//! from [`crate::nn`]. The architecture mirrors the runtime's forward pass exactly
//! (`strider_runtime::model`), and [`Model::export`] writes the policy into the runtime's
//! blob; the parity test holds them within 1e-5.
//!
//! All parameters live in one flat vector (for Adam and global gradient clipping); the
//! robot and ground embedding tables are shared by policy and value and trained by the same
//! gradient (the paper's eq. 7).
//!
//! [`export`] writes the policy into a blob and reads one back; [`scratch`] holds the
//! passes' reusable buffers.

pub mod export;
pub mod scratch;

use crate::nn::{self, Dense, Neighbours, Real};
use strider_runtime::blob::ModelKind;
use strider_runtime::graph::NODE_OBS_DIM;

pub use export::ObsNorm;
pub use scratch::BufferPool;

/// A network's shape and the task pool it embeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    /// Which network.
    pub kind: ModelKind,
    /// Actuated hinges.
    pub joints: usize,
    /// GNN width H.
    pub hidden: usize,
    /// GNN rounds T.
    pub rounds: usize,
    /// Hidden layer widths of the head (GNN) or of the MLP.
    pub layers: Vec<usize>,
    /// Robot embedding width.
    pub robot_embed: usize,
    /// Ground embedding width.
    pub env_embed: usize,
    /// Dense layers of each GNN round's feature update (1: GraphSAGE's).
    pub update_layers: usize,
    /// Width of the learnt embedding row of each graph node, read beside its observation
    /// slots (GNN only; 0: none).
    pub node_embed: usize,
    /// Rows of the node embedding table: every node of every skeleton the parameters
    /// serve (at least this graph's nodes).
    pub node_rows: usize,
    /// Hidden layer widths of a separate MLP critic on `[o ; e_robot ; e_env]` (the
    /// embeddings the policy uses); empty: the critic has the policy's architecture.
    pub critic: Vec<usize>,
    /// Robots in the table.
    pub robots: usize,
    /// Grounds in the table.
    pub grounds: usize,
    /// Graph edges (node 0 torso, node k + 1 hinge k).
    pub edges: Vec<(usize, usize)>,
    /// Per node, the flat observation index of each slot.
    pub slots: Vec<[Option<usize>; NODE_OBS_DIM]>,
}

impl Spec {
    /// Flat observation length.
    pub fn obs_dim(&self) -> usize {
        2 * self.joints + 5
    }
    fn nodes(&self) -> usize {
        self.joints + 1
    }
    fn re(&self) -> usize {
        if self.kind.uses_robot() {
            self.robot_embed
        } else {
            0
        }
    }
    fn ee(&self) -> usize {
        if self.kind.uses_env() {
            self.env_embed
        } else {
            0
        }
    }
    /// Node embedding width (0 outside a GNN).
    pub(crate) fn ne(&self) -> usize {
        if self.kind == ModelKind::GnnEmbedding {
            self.node_embed
        } else {
            0
        }
    }
    /// Width of a node's first-round features: its slots, then its embedding row.
    fn node_dim(&self) -> usize {
        NODE_OBS_DIM + self.ne()
    }
}

/// One network (policy or value) inside the flat parameters.
#[derive(Clone, Debug)]
struct Trunk {
    /// A graph network (rounds, then one head per joint node), or an MLP on the flat
    /// observation and the embeddings.
    gnn: bool,
    /// Each GNN round's first feature-update layer, `[h ; mean h_N] → H`.
    rounds: Vec<Dense>,
    /// Each round's further feature-update layers, `H → H` (none for GraphSAGE's form).
    update: Vec<Vec<Dense>>,
    head: Vec<Dense>,
}

impl Trunk {
    /// Every dense layer: each round's feature update in order, then the head (the
    /// blob's order).
    fn layers(&self) -> impl Iterator<Item = &Dense> {
        self.rounds
            .iter()
            .zip(&self.update)
            .flat_map(|(first, rest)| std::iter::once(first).chain(rest))
            .chain(&self.head)
    }
}

/// Where everything sits in the flat parameter vector.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Total parameters.
    pub len: usize,
    robot_emb: usize,
    env_emb: usize,
    /// The node embedding table, `[node_rows × node_embed]`.
    node_emb: usize,
    log_std: usize,
    policy: Trunk,
    value: Trunk,
}

impl Layout {
    /// The policy trunk's dense layers, GNN rounds first, then the head (what a blob holds
    /// of the network, in the blob's order).
    fn policy_layers(&self) -> impl Iterator<Item = &Dense> {
        self.policy.layers()
    }
}

/// A model: spec, layout and graph.
#[derive(Clone, Debug)]
pub struct Model {
    /// The shape.
    pub spec: Spec,
    /// The parameter layout.
    pub layout: Layout,
    neighbours: Neighbours,
    /// This graph's first row in the node embedding table.
    node_row: usize,
}

/// Activations kept for the backward pass of one trunk.
#[derive(Clone, Debug, Default)]
struct TrunkCache<R> {
    /// GNN: round inputs `[h ; mean h_N]`, tanh outputs, norms, normalised outputs.
    round_in: Vec<Vec<R>>,
    /// Per round, the tanh outputs of its feature update's layers before the last.
    round_hidden: Vec<Vec<Vec<R>>>,
    round_tanh: Vec<Vec<R>>,
    round_norm: Vec<Vec<R>>,
    round_out: Vec<Vec<R>>,
    /// Head input and hidden-layer outputs.
    head_in: Vec<R>,
    head_out: Vec<Vec<R>>,
    /// Final outputs (GNN: per joint node; MLP: per sample).
    out: Vec<R>,
}

/// Everything a forward pass produced and the backward pass needs.
#[derive(Clone, Debug, Default)]
pub struct Cache<R> {
    /// Samples.
    pub batch: usize,
    /// Policy means `[batch × joints]`.
    pub mean: Vec<R>,
    /// Values `[batch]`.
    pub value: Vec<R>,
    robot: Vec<usize>,
    ground: Vec<usize>,
    node_in: Vec<R>,
    /// The first GNN round's input, `[h ; mean of neighbours' h]` of `node_in`.
    node_x: Vec<R>,
    obs: Vec<R>,
    policy: TrunkCache<R>,
    value_cache: TrunkCache<R>,
}

impl<R: Real> TrunkCache<R> {
    fn recycle(self, pool: &mut BufferPool<R>) {
        let lists = [
            self.round_in,
            self.round_tanh,
            self.round_norm,
            self.round_out,
            self.head_out,
        ];
        for v in self.round_hidden.into_iter().flatten() {
            pool.give(v);
        }
        for v in lists.into_iter().flatten() {
            pool.give(v);
        }
        pool.give(self.head_in);
        pool.give(self.out);
    }
}

impl<R: Real> Cache<R> {
    /// Hands every buffer of this pass back to `pool`.
    pub fn recycle(self, pool: &mut BufferPool<R>) {
        for v in [self.mean, self.value, self.node_in, self.node_x, self.obs] {
            pool.give(v);
        }
        self.policy.recycle(pool);
        self.value_cache.recycle(pool);
    }
}

impl Model {
    /// Lays out the parameters of `spec`.
    pub fn new(spec: Spec) -> Model {
        let mut len = 0;
        let robot_emb = len;
        len += spec.robots * spec.re();
        let env_emb = len;
        len += spec.grounds * spec.ee();
        let node_emb = len;
        len += spec.node_rows.max(spec.nodes()) * spec.ne();
        let log_std = len;
        len += spec.joints;
        let trunk = |value: bool, len: &mut usize| {
            let mut rounds = Vec::new();
            let mut update = Vec::new();
            let mut width;
            let outputs;
            let critic_mlp = value && !spec.critic.is_empty();
            let gnn = spec.kind == ModelKind::GnnEmbedding && !critic_mlp;
            if gnn {
                let mut d = spec.node_dim();
                for _ in 0..spec.rounds {
                    rounds.push(Dense::alloc(2 * d, spec.hidden, len));
                    update.push(
                        (1..spec.update_layers)
                            .map(|_| Dense::alloc(spec.hidden, spec.hidden, len))
                            .collect(),
                    );
                    d = spec.hidden;
                }
                width = 2 * spec.hidden + spec.re() + spec.ee();
                outputs = 1;
            } else {
                width = spec.obs_dim() + spec.re() + spec.ee();
                outputs = if value { 1 } else { spec.joints };
            }
            let mut head = Vec::new();
            let hidden = if critic_mlp {
                &spec.critic
            } else {
                &spec.layers
            };
            for &h in hidden {
                head.push(Dense::alloc(width, h, len));
                width = h;
            }
            head.push(Dense::alloc(width, outputs, len));
            Trunk {
                gnn,
                rounds,
                update,
                head,
            }
        };
        let policy = trunk(false, &mut len);
        let value = trunk(true, &mut len);
        let neighbours = Neighbours::new(spec.nodes(), &spec.edges);
        Model {
            layout: Layout {
                len,
                robot_emb,
                env_emb,
                node_emb,
                log_std,
                policy,
                value,
            },
            spec,
            neighbours,
            node_row: 0,
        }
    }

    /// This model on another robot graph (`joints` hinges, its `edges` and `slots`), the
    /// parameters laid out as they are here: a GNN's weights read any graph, so models of
    /// several skeletons share one parameter vector. Its action noise is its own: `log σ`
    /// at `log_std_at` within this model's log-std block (lay this model out with a block
    /// as long as every skeleton's joints together), and so are its node embedding rows,
    /// from `node_row_at` (lay it out with `node_rows` for every skeleton's nodes). Only a
    /// GNN policy with the GNN critic reads a graph alone (an MLP's first layer is as wide
    /// as one skeleton's observation).
    pub fn with_graph(
        &self,
        joints: usize,
        edges: &[(usize, usize)],
        slots: &[[Option<usize>; NODE_OBS_DIM]],
        (log_std_at, node_row_at): (usize, usize),
    ) -> anyhow::Result<Model> {
        anyhow::ensure!(
            self.layout.policy.gnn && self.layout.value.gnn,
            "only the GNN policy with the GNN critic reads several skeletons ([net] critic must be empty)"
        );
        anyhow::ensure!(
            log_std_at + joints <= self.spec.joints && slots.len() == joints + 1,
            "a graph of {joints} joints at {log_std_at} does not fit a log-std block of {}",
            self.spec.joints
        );
        anyhow::ensure!(
            self.spec.ne() == 0 || node_row_at + joints < self.spec.node_rows,
            "a graph of {} nodes from row {node_row_at} does not fit a node table of {} rows",
            joints + 1,
            self.spec.node_rows
        );
        let spec = Spec {
            joints,
            edges: edges.to_vec(),
            slots: slots.to_vec(),
            ..self.spec.clone()
        };
        let neighbours = Neighbours::new(spec.nodes(), &spec.edges);
        let mut layout = self.layout.clone();
        layout.log_std += log_std_at;
        Ok(Model {
            spec,
            layout,
            neighbours,
            node_row: node_row_at,
        })
    }

    /// CleanRL's initialisation: orthogonal weights (as `torch.nn.init.orthogonal_`) with
    /// gain √2 on hidden layers, 0.01 on the policy output and 1 on the value output, zero
    /// biases, log-std 0; embeddings uniform in ±0.17 (std 0.1).
    pub fn init<R: Real>(&self, seed: u64) -> Vec<R> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let mut p = vec![R::ZERO; self.layout.len];
        let fill = |d: &Dense, gain: f64, p: &mut [R], rng: &mut rand::rngs::SmallRng| {
            let w = orthogonal(d.outputs, d.inputs, gain, rng);
            for (v, x) in p[d.w..d.w + d.inputs * d.outputs].iter_mut().zip(w) {
                *v = R::of(x);
            }
        };
        for (trunk, out_gain) in [(&self.layout.policy, 0.01), (&self.layout.value, 1.0)] {
            let n = trunk.head.len();
            for (first, rest) in trunk.rounds.iter().zip(&trunk.update) {
                for d in std::iter::once(first).chain(rest) {
                    fill(d, 2f64.sqrt(), &mut p, &mut rng);
                }
            }
            for (i, d) in trunk.head.iter().enumerate() {
                fill(
                    d,
                    if i + 1 == n { out_gain } else { 2f64.sqrt() },
                    &mut p,
                    &mut rng,
                );
            }
        }
        let emb = self.spec.robots * self.spec.re() + self.spec.grounds * self.spec.ee();
        for v in &mut p[self.layout.robot_emb..self.layout.robot_emb + emb] {
            *v = R::of(rng.random_range(-0.17..0.17));
        }
        for v in &mut p[self.node_table()] {
            *v = R::of(rng.random_range(-0.17..0.17));
        }
        p
    }

    /// The parameter indices of the whole node embedding table.
    pub fn node_table(&self) -> std::ops::Range<usize> {
        let s = &self.spec;
        self.layout.node_emb..self.layout.node_emb + s.node_rows.max(s.nodes()) * s.ne()
    }

    /// The parameter indices of this graph's node embedding rows.
    pub(crate) fn node_rows_of_graph(&self) -> std::ops::Range<usize> {
        let ne = self.spec.ne();
        let first = self.layout.node_emb + self.node_row * ne;
        first..first + self.spec.nodes() * ne
    }

    /// Multiply-accumulates of one sample's forward pass through policy and value.
    pub fn macs_per_sample(&self) -> usize {
        let s = &self.spec;
        [&self.layout.policy, &self.layout.value]
            .iter()
            .map(|t| {
                let (nodes, heads) = if t.gnn { (s.nodes(), s.joints) } else { (0, 1) };
                t.rounds
                    .iter()
                    .chain(t.update.iter().flatten())
                    .map(|d| nodes * d.inputs * d.outputs)
                    .sum::<usize>()
                    + heads * t.head.iter().map(|d| d.inputs * d.outputs).sum::<usize>()
            })
            .sum()
    }

    /// Offset of the log-std parameters in the flat vector.
    pub fn layout_log_std(&self) -> usize {
        self.layout.log_std
    }

    /// Which parameters a blob holds (the policy network and every embedding): `true` at
    /// those indices. The value trunk and `log σ` are `false`.
    pub fn policy_mask(&self) -> Vec<bool> {
        let s = &self.spec;
        let mut m = vec![false; self.layout.len];
        let mut set = |from: usize, n: usize| m[from..from + n].iter_mut().for_each(|v| *v = true);
        set(self.layout.robot_emb, s.robots * s.re());
        set(self.layout.env_emb, s.grounds * s.ee());
        let nodes = self.node_table();
        set(nodes.start, nodes.len());
        for d in self.layout.policy_layers() {
            set(d.w, d.inputs * d.outputs);
            set(d.b, d.outputs);
        }
        m
    }

    /// Everything but the value trunk: `true` at the policy's parameters and at `log σ`. As a
    /// frozen mask it leaves only the critic learning (a critic warm-up for an imported
    /// policy, whose blob carries no critic).
    pub fn actor_mask(&self) -> Vec<bool> {
        let mut m = self.policy_mask();
        let ls = self.layout.log_std;
        m[ls..ls + self.spec.joints].fill(true);
        m
    }

    /// The policy head's weights and biases (the per-joint decoder of a GNN, the whole
    /// network of an MLP): `true` at those indices.
    pub fn policy_head_mask(&self) -> Vec<bool> {
        let mut m = vec![false; self.layout.len];
        for d in &self.layout.policy.head {
            for i in (d.w..d.w + d.inputs * d.outputs).chain(d.b..d.b + d.outputs) {
                m[i] = true;
            }
        }
        m
    }

    /// The parameter indices of both embedding tables (robots', then grounds').
    pub fn embedding_tables(&self) -> std::ops::Range<usize> {
        let s = &self.spec;
        self.layout.robot_emb..self.layout.env_emb + s.grounds * s.ee()
    }

    /// The parameter indices of robot `k`'s embedding row.
    pub fn robot_row(&self, k: usize) -> std::ops::Range<usize> {
        let re = self.spec.re();
        self.layout.robot_emb + k * re..self.layout.robot_emb + (k + 1) * re
    }

    /// The parameter indices of ground `k`'s embedding row.
    pub fn ground_row(&self, k: usize) -> std::ops::Range<usize> {
        let ee = self.spec.ee();
        self.layout.env_emb + k * ee..self.layout.env_emb + (k + 1) * ee
    }

    /// The log-std slice.
    pub fn log_std<'p, R>(&self, p: &'p [R]) -> &'p [R] {
        &p[self.layout.log_std..self.layout.log_std + self.spec.joints]
    }

    /// Forward pass of policy mean and value for a batch: `obs` normalised `[batch × obs]`.
    #[cfg(test)]
    pub fn forward<R: Real>(
        &self,
        p: &[R],
        obs: &[R],
        robot: &[usize],
        ground: &[usize],
    ) -> Cache<R> {
        self.forward_in(p, obs, robot, ground, &mut BufferPool::default())
    }

    /// `Model::forward` with its buffers from `pool`.
    pub fn forward_in<R: Real>(
        &self,
        p: &[R],
        obs: &[R],
        robot: &[usize],
        ground: &[usize],
        pool: &mut BufferPool<R>,
    ) -> Cache<R> {
        self.forward_with(p, None, obs, robot, ground, pool)
    }

    /// The parameters with every dense weight transposed to `[in × out]` (the rest
    /// copied), for [`Model::forward_with`].
    pub fn transposed<R: Real>(&self, p: &[R]) -> Vec<R> {
        let mut wt = p.to_vec();
        for t in [&self.layout.policy, &self.layout.value] {
            for d in t.layers() {
                d.transpose_into(p, &mut wt);
            }
        }
        wt
    }

    /// [`Model::forward_in`] with the transposed weights `wt` ([`Model::transposed`] of
    /// `p`) when given: the same numbers, without a transposition per layer per call.
    pub fn forward_with<R: Real>(
        &self,
        p: &[R],
        wt: Option<&[R]>,
        obs: &[R],
        robot: &[usize],
        ground: &[usize],
        pool: &mut BufferPool<R>,
    ) -> Cache<R> {
        let s = &self.spec;
        let batch = robot.len();
        let mut c = Cache {
            batch,
            robot: robot.to_vec(),
            ground: ground.to_vec(),
            obs: pool.copy_of(obs),
            ..Default::default()
        };
        if s.kind == ModelKind::GnnEmbedding {
            let (n, d0, ne) = (s.nodes(), s.node_dim(), s.ne());
            let rows = &p[self.node_rows_of_graph()];
            let mut h0 = pool.zeroed(batch * n * d0);
            for b in 0..batch {
                for (node, slots) in s.slots.iter().enumerate() {
                    let h = &mut h0[(b * n + node) * d0..(b * n + node + 1) * d0];
                    for (k, slot) in slots.iter().enumerate() {
                        if let Some(i) = slot {
                            h[k] = obs[b * s.obs_dim() + i];
                        }
                    }
                    h[NODE_OBS_DIM..].copy_from_slice(&rows[node * ne..(node + 1) * ne]);
                }
            }
            let mut x = pool.take(batch * n * 2 * d0);
            nn::concat_mean_forward(&h0, batch, n, d0, &self.neighbours, &mut x);
            c.node_in = h0;
            c.node_x = x;
        }
        c.policy = self.trunk_forward(p, wt, &self.layout.policy, &c, pool);
        c.value_cache = self.trunk_forward(p, wt, &self.layout.value, &c, pool);
        // Outputs.
        c.mean = pool.copy_of(&c.policy.out);
        if self.layout.value.gnn {
            let mut value = pool.take(batch);
            for (o, v) in value
                .iter_mut()
                .zip(c.value_cache.out.chunks_exact(s.joints))
            {
                *o = v.iter().fold(R::ZERO, |a, &x| a + x) / R::of(s.joints as f64);
            }
            c.value = value;
        } else {
            c.value = pool.copy_of(&c.value_cache.out);
        }
        c
    }

    fn embed_into<R: Real>(&self, p: &[R], robot: usize, ground: usize, out: &mut [R]) {
        let (re, ee) = (self.spec.re(), self.spec.ee());
        out[..re].copy_from_slice(
            &p[self.layout.robot_emb + robot * re..self.layout.robot_emb + (robot + 1) * re],
        );
        out[re..re + ee].copy_from_slice(
            &p[self.layout.env_emb + ground * ee..self.layout.env_emb + (ground + 1) * ee],
        );
    }

    /// The GNN head's input layout for the samples of `c`.
    fn joint_rows<'a, R: Real>(&self, c: &'a Cache<R>) -> nn::JointRows<'a> {
        nn::JointRows {
            joints: self.spec.joints,
            robot: &c.robot[..c.batch],
            ground: &c.ground[..c.batch],
            robot_emb: (self.layout.robot_emb, self.spec.re()),
            env_emb: (self.layout.env_emb, self.spec.ee()),
        }
    }

    fn trunk_forward<R: Real>(
        &self,
        p: &[R],
        wt: Option<&[R]>,
        t: &Trunk,
        c: &Cache<R>,
        pool: &mut BufferPool<R>,
    ) -> TrunkCache<R> {
        let s = &self.spec;
        let batch = c.batch;
        let mut tc = TrunkCache::default();
        let (re, ee) = (s.re(), s.ee());
        let rows;
        if t.gnn {
            let n = s.nodes();
            let mut d = s.node_dim();
            for (layer, rest) in t.rounds.iter().zip(&t.update) {
                // Every buffer below is written in full before it is read. The first
                // round's input, the observations', is shared by both trunks
                // (`Cache::node_x`); an empty entry stands for it in `round_in`.
                let x = tc.round_out.last().map(|h| {
                    let mut x = pool.take(batch * n * 2 * d);
                    nn::concat_mean_forward(h, batch, n, d, &self.neighbours, &mut x);
                    x
                });
                let hd = layer.outputs;
                let mut y = pool.take(batch * n * hd);
                layer.forward_with(p, wt, x.as_deref().unwrap_or(&c.node_x), batch * n, &mut y);
                let x = x.unwrap_or_default();
                nn::tanh_inplace(&mut y);
                // The FeatureUpdate MLP's further layers, H → H each.
                let mut hidden = Vec::with_capacity(rest.len());
                for l in rest {
                    let mut z = pool.take(batch * n * hd);
                    l.forward_with(p, wt, &y, batch * n, &mut z);
                    nn::tanh_inplace(&mut z);
                    hidden.push(std::mem::replace(&mut y, z));
                }
                tc.round_hidden.push(hidden);
                let mut norms = pool.take(batch * n);
                let mut out = pool.take(batch * n * hd);
                nn::l2norm_forward(&y, hd, &mut out, &mut norms);
                tc.round_in.push(x);
                tc.round_tanh.push(y);
                tc.round_norm.push(norms);
                tc.round_out.push(out);
                d = hd;
            }
            let h = tc.round_out.last().unwrap_or(&c.node_in);
            // Head input per joint node: [h_i ; h_torso ; e_robot ; e_env].
            let e = self.joint_rows(c);
            rows = batch * s.joints;
            let mut x = pool.take(rows * e.width(d));
            nn::joint_rows_forward(h, n, d, &e, p, &mut x);
            tc.head_in = x;
        } else {
            let od = s.obs_dim();
            let width = od + re + ee;
            rows = batch;
            let mut x = pool.take(rows * width);
            for b in 0..batch {
                let r = &mut x[b * width..(b + 1) * width];
                r[..od].copy_from_slice(&c.obs[b * od..(b + 1) * od]);
                self.embed_into(p, c.robot[b], c.ground[b], &mut r[od..]);
            }
            tc.head_in = x;
        }
        let nl = t.head.len();
        for (i, layer) in t.head.iter().enumerate() {
            let input = if i == 0 {
                &tc.head_in
            } else {
                &tc.head_out[i - 1]
            };
            let mut y = pool.take(rows * layer.outputs);
            layer.forward_with(p, wt, input, rows, &mut y);
            if i + 1 < nl {
                nn::tanh_inplace(&mut y);
                tc.head_out.push(y);
            } else {
                tc.out = y;
            }
        }
        tc
    }

    /// Backward: accumulates into `g` the gradients of `Σ dmean ⊙ mean + Σ dvalue ⊙ value`.
    #[cfg(test)]
    pub fn backward<R: Real>(&self, p: &[R], c: &Cache<R>, dmean: &[R], dvalue: &[R], g: &mut [R]) {
        self.backward_in(p, c, dmean, dvalue, g, &mut BufferPool::default())
    }

    /// `Model::backward` with its buffers from `pool`.
    pub fn backward_in<R: Real>(
        &self,
        p: &[R],
        c: &Cache<R>,
        dmean: &[R],
        dvalue: &[R],
        g: &mut [R],
        pool: &mut BufferPool<R>,
    ) {
        let s = &self.spec;
        if self.layout.value.gnn {
            let inv = R::ONE / R::of(s.joints as f64);
            let dv: Vec<R> = dvalue
                .iter()
                .flat_map(|&d| std::iter::repeat_n(d * inv, s.joints))
                .collect();
            self.trunk_backward(p, &self.layout.policy, &c.policy, c, dmean, g, pool);
            self.trunk_backward(p, &self.layout.value, &c.value_cache, c, &dv, g, pool);
        } else {
            self.trunk_backward(p, &self.layout.policy, &c.policy, c, dmean, g, pool);
            self.trunk_backward(p, &self.layout.value, &c.value_cache, c, dvalue, g, pool);
        }
    }

    /// Adds the node rows' part of `dh0`, the gradient of the first-round features
    /// `[batch × nodes × (slots + node_embed)]`, to their parameters in `g`.
    fn node_embed_backward<R: Real>(&self, dh0: &[R], batch: usize, g: &mut [R]) {
        let (n, d0, ne) = (self.spec.nodes(), self.spec.node_dim(), self.spec.ne());
        if ne == 0 {
            return;
        }
        let rows = self.node_rows_of_graph();
        let gr = &mut g[rows];
        for b in 0..batch {
            for node in 0..n {
                let from = &dh0[(b * n + node) * d0 + NODE_OBS_DIM..(b * n + node + 1) * d0];
                for (a, &v) in gr[node * ne..(node + 1) * ne].iter_mut().zip(from) {
                    *a += v;
                }
            }
        }
    }

    fn embed_backward<R: Real>(&self, robot: usize, ground: usize, d: &[R], g: &mut [R]) {
        let (re, ee) = (self.spec.re(), self.spec.ee());
        for (a, &v) in g
            [self.layout.robot_emb + robot * re..self.layout.robot_emb + (robot + 1) * re]
            .iter_mut()
            .zip(&d[..re])
        {
            *a += v;
        }
        for (a, &v) in g[self.layout.env_emb + ground * ee..self.layout.env_emb + (ground + 1) * ee]
            .iter_mut()
            .zip(&d[re..re + ee])
        {
            *a += v;
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn trunk_backward<R: Real>(
        &self,
        p: &[R],
        t: &Trunk,
        tc: &TrunkCache<R>,
        c: &Cache<R>,
        dout: &[R],
        g: &mut [R],
        pool: &mut BufferPool<R>,
    ) {
        let s = &self.spec;
        let batch = c.batch;
        let rows = if t.gnn { batch * s.joints } else { batch };
        let nl = t.head.len();
        let (re, ee) = (s.re(), s.ee());
        let gnn = t.gnn;
        let mut dy = pool.copy_of(dout);
        for i in (1..nl).rev() {
            let layer = &t.head[i];
            // Written in full by the product (β = 0).
            let mut dx = pool.take(rows * layer.inputs);
            layer.backward(p, &tc.head_out[i - 1], &dy, rows, g, Some(&mut dx));
            nn::tanh_backward(&tc.head_out[i - 1], &mut dx);
            pool.give(std::mem::replace(&mut dy, dx));
        }
        // The head's input: the GNN's node features (all of it passed on), or the MLP's
        // observation and embeddings (only the embeddings' part is needed).
        let first = &t.head[0];
        let mut dhead_in = pool.take(rows * if gnn { first.inputs } else { re + ee });
        first.backward(
            p,
            &tc.head_in,
            &dy,
            rows,
            g,
            gnn.then_some(&mut dhead_in[..]),
        );
        if !gnn && re + ee > 0 {
            let embeddings = first.inputs - re - ee..first.inputs;
            first.input_gradient_cols(p, &dy, rows, embeddings, &mut dhead_in);
        }
        pool.give(dy);
        if gnn {
            let n = s.nodes();
            let d = t.rounds.last().map_or(s.node_dim(), |l| l.outputs);
            let mut dh = pool.zeroed(batch * n * d);
            nn::joint_rows_backward(&dhead_in, n, d, &self.joint_rows(c), &mut dh, g);
            if t.rounds.is_empty() {
                self.node_embed_backward(&dh, batch, g);
            }
            for (ti, layer) in t.rounds.iter().enumerate().rev() {
                let hd = layer.outputs;
                let mut dy = pool.take(batch * n * hd);
                nn::l2norm_backward(&tc.round_out[ti], &tc.round_norm[ti], hd, &dh, &mut dy);
                nn::tanh_backward(&tc.round_tanh[ti], &mut dy);
                // Back through the feature update's further layers, last first.
                let hidden = &tc.round_hidden[ti];
                for (k, l) in t.update[ti].iter().enumerate().rev() {
                    let mut dz = pool.take(batch * n * hd);
                    l.backward(p, &hidden[k], &dy, batch * n, g, Some(&mut dz));
                    nn::tanh_backward(&hidden[k], &mut dz);
                    pool.give(std::mem::replace(&mut dy, dz));
                }
                if ti == 0 {
                    // The first round's input is the observation, and the node rows: only
                    // they take a gradient.
                    if s.ne() == 0 {
                        layer.backward(p, &c.node_x, &dy, batch * n, g, None);
                    } else {
                        let d0 = s.node_dim();
                        let mut dx = pool.take(batch * n * layer.inputs);
                        layer.backward(p, &c.node_x, &dy, batch * n, g, Some(&mut dx));
                        let mut dh0 = pool.zeroed(batch * n * d0);
                        nn::concat_mean_backward(&dx, batch, n, d0, &self.neighbours, &mut dh0);
                        self.node_embed_backward(&dh0, batch, g);
                        pool.give(dx);
                        pool.give(dh0);
                    }
                    pool.give(dy);
                    break;
                }
                let mut dx = pool.take(batch * n * layer.inputs);
                layer.backward(p, &tc.round_in[ti], &dy, batch * n, g, Some(&mut dx));
                let din = layer.inputs / 2;
                let mut dprev = pool.zeroed(batch * n * din);
                nn::concat_mean_backward(&dx, batch, n, din, &self.neighbours, &mut dprev);
                pool.give(dx);
                pool.give(dy);
                pool.give(std::mem::replace(&mut dh, dprev));
            }
            pool.give(dh);
        } else if re + ee > 0 {
            for (b, d) in dhead_in.chunks_exact(re + ee).enumerate().take(batch) {
                self.embed_backward(c.robot[b], c.ground[b], d, g);
            }
        }
        pool.give(dhead_in);
    }
}

/// A `rows × cols` row-major matrix with orthonormal rows or columns (whichever are fewer),
/// times `gain`: the Q of a Gaussian matrix's QR, signs fixed by R's diagonal.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut rand::rngs::SmallRng) -> Vec<f64> {
    use rand::Rng;
    let (tall, wide) = (rows.max(cols), rows.min(cols));
    let mut normal = || {
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let a = nalgebra::DMatrix::<f64>::from_fn(tall, wide, |_, _| normal());
    let qr = a.qr();
    let (q, r) = (qr.q(), qr.r());
    let mut out = vec![0.0; rows * cols];
    for i in 0..tall {
        for j in 0..wide {
            let v = gain * q[(i, j)] * r[(j, j)].signum();
            // tall × wide is W itself when rows ≥ cols, else its transpose.
            if rows >= cols {
                out[i * cols + j] = v;
            } else {
                out[j * cols + i] = v;
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Every model kind, for the tests that cover them all.
    const KINDS: [ModelKind; 4] = [
        ModelKind::GnnEmbedding,
        ModelKind::Mlp,
        ModelKind::MlpRobotEmbedding,
        ModelKind::MlpEmbedding,
    ];
    use rand::{Rng, SeedableRng};
    use strider_runtime::blob::Policy;

    /// Every kind with GraphSAGE's one-layer feature update, and the GNN with the paper's
    /// two- and three-layer FeatureUpdate MLP.
    /// Every kind, and the GNN with deeper feature updates and with node embeddings:
    /// (kind, update layers, node embedding width).
    fn variants() -> Vec<(ModelKind, usize, usize)> {
        let mut v: Vec<_> = KINDS.iter().map(|&k| (k, 1, 0)).collect();
        let gnn = ModelKind::GnnEmbedding;
        v.extend([(gnn, 2, 0), (gnn, 3, 0), (gnn, 1, 4), (gnn, 2, 3)]);
        v
    }

    /// Every kind with a separate MLP critic: its gradient against finite differences, and
    /// the exported blob unchanged by it (the critic is not in the blob).
    #[test]
    fn a_separate_critic_trains_and_stays_out_of_the_blob() {
        for kind in KINDS {
            let m = Model::new(Spec {
                critic: vec![7, 5],
                ..spec(kind)
            });
            let plain = Model::new(spec(kind));
            let worst = worst_gradient_error(&m, 5, &[1, 0, 3], &[2, 2, 0]);
            assert!(
                worst < 1e-5,
                "{kind:?}: worst relative gradient error {worst}"
            );
            // The policy's parameters sit where the plain model has them (the critic comes
            // after): with the same policy values, the same blob.
            let plain_p: Vec<f32> = plain.init(2);
            let mut pf: Vec<f32> = m.init(2);
            let n = plain_p.len().min(pf.len());
            assert_eq!(m.policy_mask()[..n], plain.policy_mask()[..n]);
            for (i, keep) in plain.policy_mask().into_iter().enumerate() {
                if keep {
                    pf[i] = plain_p[i];
                }
            }
            let norm = ObsNorm {
                mean: vec![0.0; 11],
                var: vec![1.0; 11],
                clip: 10.0,
                eps: 1e-8,
            };
            let names = |n: usize, p: &str| (0..n).map(|i| format!("{p}{i}")).collect::<Vec<_>>();
            let (robots, grounds) = (names(4, "r"), names(3, "g"));
            let a = m.export(&pf, &norm, &robots, &grounds, 8000, "t").unwrap();
            let b = plain
                .export(&plain_p, &norm, &robots, &grounds, 8000, "t")
                .unwrap();
            assert!(a == b, "{kind:?}: the critic changed the blob");
        }
    }

    /// The trainer's forward and the runtime's forward on the exported blob agree within
    /// 1e-5 (actions before clamping are inside ±1 here).
    #[test]
    fn exported_blob_matches_the_trainer_forward() {
        use strider_runtime::blob::Policy;
        use strider_runtime::model::{forward, Workspace};
        for (kind, update_layers, node_embed) in variants() {
            let mut sp = spec(kind);
            sp.update_layers = update_layers;
            sp.node_embed = node_embed;
            sp.hidden = 64;
            sp.rounds = 3;
            sp.layers = vec![64];
            sp.robot_embed = 16;
            sp.env_embed = 16;
            let m = Model::new(sp);
            let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
            let mut p: Vec<f32> = m.init(4);
            // Make the policy output layer matter (the init's 0.01 gain is tiny).
            for v in &mut p {
                *v += rng.random_range(-0.05..0.05);
            }
            let norm = ObsNorm {
                mean: (0..11).map(|_| rng.random_range(-0.5..0.5)).collect(),
                var: (0..11).map(|_| rng.random_range(0.1..4.0)).collect(),
                clip: 10.0,
                eps: 1e-8,
            };
            let robots: Vec<String> = (0..4).map(|i| format!("r{i}")).collect();
            let grounds: Vec<String> = (0..3).map(|i| format!("g{i}")).collect();
            let blob = m
                .export(&p, &norm, &robots, &grounds, 8000, "parity")
                .expect("export");
            let policy = Policy::from_bytes(&blob).expect("valid blob");
            let mut ws = Workspace::new();
            for case in 0..20 {
                let raw: Vec<f32> = (0..11).map(|_| rng.random_range(-3.0..3.0)).collect();
                let (r, g) = (case % 4, case % 3);
                let mut normed = vec![0.0f32; 11];
                norm.apply(&raw, &mut normed);
                let c = m.forward(&p, &normed, &[r], &[g]);
                let mut a = [0.0f32; 3];
                forward(&policy, &mut ws, &raw, r as u16, g as u16, &mut a)
                    .expect("runtime forward");
                for (k, &ak) in a.iter().enumerate() {
                    let want = c.mean[k].clamp(-1.0, 1.0);
                    assert!(
                        (ak - want).abs() < 1e-5,
                        "{kind:?} case {case} action {k}: runtime {} trainer {}",
                        ak,
                        c.mean[k]
                    );
                }
            }
        }
    }

    /// A small model of the Hopper's graph for the tests.
    pub(crate) fn spec(kind: ModelKind) -> Spec {
        let joints = 3;
        Spec {
            kind,
            joints,
            hidden: 6,
            rounds: 2,
            layers: vec![5],
            robot_embed: 3,
            env_embed: 2,
            update_layers: 1,
            node_embed: 0,
            node_rows: 0,
            critic: Vec::new(),
            robots: 4,
            grounds: 3,
            edges: vec![(0, 1), (1, 2), (2, 3)],
            slots: (0..=joints)
                .map(|n| strider_runtime::graph::node_slots(joints, n).expect("slots"))
                .collect(),
        }
    }

    /// The forward pass on pre-transposed weights is the plain one, bit for bit, for every
    /// kind, one sample (the rollout's) and a chunk of 32 (the update's).
    #[test]
    fn forward_on_transposed_weights_is_the_same() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(21);
        for kind in KINDS {
            let m = Model::new(spec(kind));
            let p = m.init::<f32>(5);
            let wt = m.transposed(&p);
            for batch in [1usize, 32] {
                let obs: Vec<f32> = (0..batch * m.spec.obs_dim())
                    .map(|_| rng.random_range(-2.0..2.0))
                    .collect();
                let robot: Vec<usize> = (0..batch).map(|i| i % 4).collect();
                let ground: Vec<usize> = (0..batch).map(|i| i % 3).collect();
                let a = m.forward(&p, &obs, &robot, &ground);
                let b = m.forward_with(
                    &p,
                    Some(&wt),
                    &obs,
                    &robot,
                    &ground,
                    &mut BufferPool::default(),
                );
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a.mean), bits(&b.mean), "{kind:?} batch {batch}: mean");
                assert_eq!(
                    bits(&a.value),
                    bits(&b.value),
                    "{kind:?} batch {batch}: value"
                );
            }
        }
    }

    #[test]
    fn import_inverts_export_for_every_kind() {
        for (kind, update_layers, node_embed) in variants() {
            let m = Model::new(Spec {
                update_layers,
                node_embed,
                ..spec(kind)
            });
            let p = m.init::<f32>(3);
            let norm = ObsNorm {
                mean: vec![0.0; 11],
                var: vec![1.0; 11],
                clip: 10.0,
                eps: 1e-8,
            };
            let robots: Vec<String> = (0..4).map(|i| format!("r{i}")).collect();
            let grounds: Vec<String> = (0..3).map(|i| format!("g{i}")).collect();
            let blob = m
                .export(&p, &norm, &robots, &grounds, 8000, "import")
                .expect("export");
            let policy = Policy::from_bytes(&blob).expect("valid blob");
            let fresh = m.init::<f32>(4);
            let mut q = fresh.clone();
            m.import_policy(&mut q, &policy).expect("import");
            let mask = m.policy_mask();
            assert!(
                mask.iter().any(|&f| f) && mask.iter().any(|&f| !f),
                "{kind:?}"
            );
            for (i, &f) in mask.iter().enumerate() {
                let want = if f { p[i] } else { fresh[i] };
                assert_eq!(q[i].to_bits(), want.to_bits(), "{kind:?} parameter {i}");
            }
        }
        // Another shape is refused.
        let m = Model::new(spec(ModelKind::GnnEmbedding));
        let mut other = spec(ModelKind::GnnEmbedding);
        other.hidden = 7;
        let o = Model::new(other);
        let blob = o
            .export(
                &o.init::<f32>(1),
                &ObsNorm {
                    mean: vec![0.0; 11],
                    var: vec![1.0; 11],
                    clip: 10.0,
                    eps: 1e-8,
                },
                &(0..4).map(|i| format!("r{i}")).collect::<Vec<_>>(),
                &(0..3).map(|i| format!("g{i}")).collect::<Vec<_>>(),
                8000,
                "other",
            )
            .expect("export");
        let policy = Policy::from_bytes(&blob).expect("valid");
        assert!(m.import_policy(&mut m.init::<f32>(1), &policy).is_err());
    }

    #[test]
    fn orthogonal_init_is_orthogonal() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
        for (rows, cols) in [(8, 5), (5, 8), (6, 6)] {
            let w = orthogonal(rows, cols, 2.0, &mut rng);
            // The smaller side is orthonormal (× gain²).
            let (n, m) = (rows.min(cols), rows.max(cols));
            for a in 0..n {
                for b in 0..n {
                    let dot: f64 = (0..m)
                        .map(|k| {
                            if rows >= cols {
                                w[k * cols + a] * w[k * cols + b]
                            } else {
                                w[a * cols + k] * w[b * cols + k]
                            }
                        })
                        .sum();
                    let want = if a == b { 4.0 } else { 0.0 };
                    assert!(
                        (dot - want).abs() < 1e-9,
                        "{rows}x{cols}: <{a},{b}> = {dot}"
                    );
                }
            }
        }
    }

    /// The worst relative error of `m`'s whole gradient (policy mean and value, every
    /// parameter including the embedding tables) against central differences, in f64, on a
    /// random batch of `robot.len()` samples.
    fn worst_gradient_error(m: &Model, seed: u64, robot: &[usize], ground: &[usize]) -> f64 {
        let mut p: Vec<f64> = m.init(1);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        // Larger output weights than the init, so every path carries gradient.
        p.iter_mut().for_each(|v| *v += rng.random_range(-0.3..0.3));
        let batch = robot.len();
        let obs: Vec<f64> = (0..batch * 11)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let wm: Vec<f64> = (0..batch * 3)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let wv: Vec<f64> = (0..batch).map(|_| rng.random_range(-1.0..1.0)).collect();
        let loss = |p: &[f64]| {
            let c = m.forward(p, &obs, robot, ground);
            c.mean.iter().zip(&wm).map(|(a, b)| a * b).sum::<f64>()
                + c.value.iter().zip(&wv).map(|(a, b)| a * b).sum::<f64>()
        };
        let c = m.forward(&p, &obs, robot, ground);
        assert_eq!(c.value.len(), batch);
        let mut g = vec![0.0; p.len()];
        m.backward(&p, &c, &wm, &wv, &mut g);
        crate::nn::worst_fd_error(&p, &g, 1e-4, &loss)
    }

    /// The whole network's gradient against central differences, every kind and feature
    /// update depth.
    #[test]
    fn full_model_gradients_match_finite_differences() {
        for (kind, update_layers, node_embed) in variants() {
            let m = Model::new(Spec {
                update_layers,
                node_embed,
                ..spec(kind)
            });
            let worst = worst_gradient_error(&m, 2, &[0, 3, 1, 3], &[2, 0, 1, 1]);
            assert!(
                worst < 1e-5,
                "{kind:?}: worst relative gradient error {worst}"
            );
        }
    }
}
