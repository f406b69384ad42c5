//! Shared test helpers: random policies of several shapes, and an independent f64
//! reference forward pass written from the paper's equations (logical row-major weights).
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use strider_runtime::blob::{
    encode, encoded_len, manifest_tensors, Activation, Architecture, GraphSpec, Manifest,
    ModelKind, Named, Role,
};
use strider_runtime::graph::{node_slots, NODE_OBS_DIM};

/// A random policy: its blob bytes and the logical tensors (in `manifest_tensors` order).
pub struct Random {
    pub blob: Vec<u8>,
    pub arch: Architecture,
    pub tensors: Vec<(Role, u16, u16, Vec<f32>)>,
    pub edges: Vec<(usize, usize)>,
    pub slots: Vec<[Option<usize>; NODE_OBS_DIM]>,
    pub clip: f32,
    pub eps: f32,
}

pub const ROBOT_NAMES: [&str; 5] = ["r0", "r1", "r2", "r3", "r4"];
pub const GROUND_NAMES: [&str; 3] = ["ice", "snow", "grass"];

/// Builds a policy; `joints` hinges in a chain (`tree` = a branching tree instead).
#[allow(clippy::too_many_arguments)]
pub fn random_policy(
    kind: ModelKind,
    joints: usize,
    hidden: u16,
    rounds: u8,
    layers: &[u16],
    embed: u16,
    tree: bool,
    seed: u64,
) -> Random {
    random_policy_with_update(kind, joints, hidden, rounds, layers, embed, tree, seed, 1)
}

/// [`random_policy`] with `update_layers` dense layers in each round's feature update.
#[allow(clippy::too_many_arguments)]
pub fn random_policy_with_update(
    kind: ModelKind,
    joints: usize,
    hidden: u16,
    rounds: u8,
    layers: &[u16],
    embed: u16,
    tree: bool,
    seed: u64,
    update_layers: u8,
) -> Random {
    random_gnn_policy(
        kind,
        joints,
        (hidden, rounds),
        layers,
        embed,
        tree,
        seed,
        (update_layers, 0),
    )
}

/// [`random_policy_with_update`] with `node_embed` values of node embedding per node (a GNN
/// with `node_embed` > 0 is a version-4 blob).
#[allow(clippy::too_many_arguments)]
pub fn random_gnn_policy(
    kind: ModelKind,
    joints: usize,
    (hidden, rounds): (u16, u8),
    layers: &[u16],
    embed: u16,
    tree: bool,
    seed: u64,
    (update_layers, node_embed): (u8, u16),
) -> Random {
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let nodes = joints + 1;
    let edges: Vec<(usize, usize)> = (1..nodes)
        .map(|n| (if tree { (n - 1) / 2 } else { n - 1 }, n))
        .collect();
    let slots: Vec<_> = (0..nodes)
        .map(|n| node_slots(joints, n).expect("slots"))
        .collect();
    let kinds: Vec<u8> = (0..nodes).map(|n| if n == 0 { 0 } else { 1 }).collect();
    let edge_bytes: Vec<u8> = edges
        .iter()
        .flat_map(|&(a, b)| [a as u8, b as u8])
        .collect();
    let slot_bytes: Vec<u8> = slots
        .iter()
        .flat_map(|s| s.iter().map(|x| x.map_or(255, |i| i as u8)))
        .collect();
    let obs_dim = (2 * joints + 5) as u16;
    let gnn = kind == ModelKind::GnnEmbedding;
    let arch = Architecture {
        model: kind,
        activation: Activation::Tanh,
        obs_dim,
        action_dim: joints as u16,
        hidden: if gnn { hidden } else { 0 },
        rounds: if gnn { rounds } else { 0 },
        robot_embed: if kind.uses_robot() { embed } else { 0 },
        env_embed: if kind.uses_env() { embed } else { 0 },
        layers: heapless::Vec::from_slice(layers).expect("layers"),
        update_layers,
        node_embed,
    };
    let mut robots = heapless::Vec::new();
    for (i, n) in ROBOT_NAMES.iter().enumerate() {
        robots
            .push(Named {
                id: i as u16,
                name: n,
            })
            .expect("robots");
    }
    let mut grounds = heapless::Vec::new();
    for (i, n) in GROUND_NAMES.iter().enumerate() {
        grounds
            .push(Named {
                id: i as u16,
                name: n,
            })
            .expect("grounds");
    }
    let manifest = Manifest {
        arch: arch.clone(),
        graph: GraphSpec {
            kinds: &kinds,
            edges: &edge_bytes,
            slots: &slot_bytes,
        },
        robots,
        grounds,
        obs_clip: 5.0,
        obs_eps: 1e-8,
        control_period_us: 8000,
        note: "test",
        tensors: heapless::Vec::new(),
        extra_graphs: heapless::Vec::new(),
        robot_graph: &[],
        estimator: None,
    };
    let req = manifest_tensors(&manifest);
    let tensors: Vec<(Role, u16, u16, Vec<f32>)> = req
        .iter()
        .map(|&(role, rows, cols)| {
            let n = rows as usize * cols as usize;
            let v: Vec<f32> = match role {
                Role::ObsVar => (0..n).map(|_| rng.random_range(0.05..3.0)).collect(),
                Role::ActionLow => vec![-1.0; n],
                Role::ActionHigh => vec![1.0; n],
                Role::ObsMean => (0..n).map(|_| rng.random_range(-0.5..0.5)).collect(),
                Role::LayerBias(_) | Role::RoundBias(_) | Role::RoundLayerBias(..) => {
                    (0..n).map(|_| rng.random_range(-0.1..0.1)).collect()
                }
                Role::LayerWeight(l) if l as usize == layers.len() => {
                    // A small output layer keeps actions inside the limits (not clamped).
                    let scale = 0.4 / (cols as f32).sqrt();
                    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
                }
                _ => {
                    let scale = 1.5 / (cols as f32).sqrt();
                    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
                }
            };
            (role, rows, cols, v)
        })
        .collect();
    let values: Vec<&[f32]> = tensors.iter().map(|t| t.3.as_slice()).collect();
    let len = encoded_len(&manifest).expect("len");
    let mut blob = vec![0u8; len];
    let n = encode(&manifest, &values, &mut blob).expect("encode");
    assert_eq!(n, len);
    Random {
        blob,
        arch,
        tensors,
        edges,
        slots,
        clip: 5.0,
        eps: 1e-8,
    }
}

impl Random {
    fn t(&self, role: Role) -> &[f32] {
        &self.tensors.iter().find(|t| t.0 == role).expect("tensor").3
    }

    /// f64 dense layer on logical row-major weights.
    fn dense(&self, w: Role, b: Role, x: &[f64], tanh: bool) -> Vec<f64> {
        let (_, rows, cols, wv) = self.tensors.iter().find(|t| t.0 == w).expect("w");
        let bv = self.t(b);
        (0..*rows as usize)
            .map(|r| {
                let s: f64 = bv[r] as f64
                    + (0..*cols as usize)
                        .map(|c| wv[r * *cols as usize + c] as f64 * x[c])
                        .sum::<f64>();
                if tanh {
                    s.tanh()
                } else {
                    s
                }
            })
            .collect()
    }

    fn mlp(&self, x: Vec<f64>) -> Vec<f64> {
        let mut h = x;
        for l in 0..self.arch.layers.len() {
            h = self.dense(
                Role::LayerWeight(l as u8),
                Role::LayerBias(l as u8),
                &h,
                true,
            );
        }
        let l = self.arch.layers.len() as u8;
        self.dense(Role::LayerWeight(l), Role::LayerBias(l), &h, false)
    }

    /// The reference forward pass, in f64.
    pub fn reference(&self, obs: &[f32], robot: usize, ground: usize) -> Vec<f64> {
        let a = &self.arch;
        let (mean, var) = (self.t(Role::ObsMean), self.t(Role::ObsVar));
        let norm: Vec<f64> = obs
            .iter()
            .enumerate()
            .map(|(i, &o)| {
                ((o as f64 - mean[i] as f64) / (var[i] as f64 + self.eps as f64).sqrt())
                    .clamp(-self.clip as f64, self.clip as f64)
            })
            .collect();
        let emb = |role: Role, row: usize, dim: u16| -> Vec<f64> {
            let t = self.t(role);
            (0..dim as usize)
                .map(|k| t[row * dim as usize + k] as f64)
                .collect()
        };
        let out: Vec<f64> = match a.model {
            ModelKind::GnnEmbedding => {
                let nodes = self.slots.len();
                let ne = a.node_embed as usize;
                let mut h: Vec<Vec<f64>> = self
                    .slots
                    .iter()
                    .enumerate()
                    .map(|(n, s)| {
                        let mut v: Vec<f64> =
                            s.iter().map(|x| x.map_or(0.0, |i| norm[i])).collect();
                        if ne > 0 {
                            v.extend(emb(Role::NodeEmbedding(0), n, a.node_embed));
                        }
                        v
                    })
                    .collect();
                for t in 0..a.rounds {
                    let next: Vec<Vec<f64>> = (0..nodes)
                        .map(|i| {
                            let nb: Vec<usize> = self
                                .edges
                                .iter()
                                .filter_map(|&(p, c)| {
                                    if p == i {
                                        Some(c)
                                    } else if c == i {
                                        Some(p)
                                    } else {
                                        None
                                    }
                                })
                                .collect();
                            let d = h[i].len();
                            let mut agg = vec![0.0; d];
                            for &j in &nb {
                                for k in 0..d {
                                    agg[k] += h[j][k];
                                }
                            }
                            if !nb.is_empty() {
                                agg.iter_mut().for_each(|g| *g /= nb.len() as f64);
                            }
                            let mut x = h[i].clone();
                            x.extend(agg);
                            let mut y =
                                self.dense(Role::RoundWeight(t), Role::RoundBias(t), &x, true);
                            for k in 1..a.update_layers {
                                y = self.dense(
                                    Role::RoundLayerWeight(t, k),
                                    Role::RoundLayerBias(t, k),
                                    &y,
                                    true,
                                );
                            }
                            let n = y.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
                            y.iter().map(|v| v / n).collect()
                        })
                        .collect();
                    h = next;
                }
                (0..a.action_dim as usize)
                    .map(|k| {
                        let mut x = h[k + 1].clone();
                        x.extend(h[0].iter());
                        x.extend(emb(Role::RobotEmbedding, robot, a.robot_embed));
                        x.extend(emb(Role::EnvEmbedding, ground, a.env_embed));
                        self.mlp(x)[0]
                    })
                    .collect()
            }
            kind => {
                let mut x = norm.clone();
                if kind.uses_robot() {
                    x.extend(emb(Role::RobotEmbedding, robot, a.robot_embed));
                }
                if kind.uses_env() {
                    x.extend(emb(Role::EnvEmbedding, ground, a.env_embed));
                }
                self.mlp(x)
            }
        };
        out.iter().map(|v| v.clamp(-1.0, 1.0)).collect()
    }
}

/// A ground estimator added to a random policy: the blob (version 5) and the estimator's
/// logical tensors (weight, bias per layer).
pub struct WithEstimator {
    pub blob: Vec<u8>,
    pub layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
}

impl Random {
    /// The same blob with ground row `row` renamed `name` (e.g. the `any` row).
    pub fn with_ground_named(&self, row: usize, name: &'static str) -> Vec<u8> {
        use strider_runtime::blob::Policy;
        let p = Policy::from_bytes(&self.blob).expect("valid");
        let mut manifest = p.manifest.clone();
        manifest.grounds[row].name = name;
        let values: Vec<&[f32]> = self.tensors.iter().map(|t| t.3.as_slice()).collect();
        let mut blob = vec![0u8; encoded_len(&manifest).expect("len")];
        encode(&manifest, &values, &mut blob).expect("encode");
        blob
    }

    /// This policy with a random ground estimator of `window` steps and `hidden` layers.
    pub fn with_estimator(&self, window: u8, hidden: &[u16], seed: u64) -> WithEstimator {
        use strider_runtime::blob::{EstimatorSpec, Policy};
        let p = Policy::from_bytes(&self.blob).expect("valid");
        let mut manifest = p.manifest.clone();
        manifest.estimator = Some(EstimatorSpec {
            window,
            hidden: heapless::Vec::from_slice(hidden).expect("hidden"),
            smoothing: 0.0,
        });
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let mut values: Vec<Vec<f32>> = self.tensors.iter().map(|t| t.3.clone()).collect();
        let mut layers = Vec::new();
        let req = manifest_tensors(&manifest);
        for pair in req[self.tensors.len()..].chunks(2) {
            let (rows, cols) = (pair[0].1 as usize, pair[0].2 as usize);
            let s = 2.0 / (cols as f32).sqrt();
            let w: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-s..s)).collect();
            let b: Vec<f32> = (0..rows).map(|_| rng.random_range(-0.2..0.2)).collect();
            values.push(w.clone());
            values.push(b.clone());
            layers.push((w, b, rows, cols));
        }
        let refs: Vec<&[f32]> = values.iter().map(|v| v.as_slice()).collect();
        let len = encoded_len(&manifest).expect("len");
        let mut blob = vec![0u8; len];
        encode(&manifest, &refs, &mut blob).expect("encode");
        WithEstimator { blob, layers }
    }
}

impl WithEstimator {
    /// The estimator's logits for the input vector `x`, in f64.
    pub fn reference_logits(&self, x: &[f32]) -> Vec<f64> {
        let mut h: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        for (k, (w, b, rows, cols)) in self.layers.iter().enumerate() {
            let last = k + 1 == self.layers.len();
            h = (0..*rows)
                .map(|r| {
                    let s = b[r] as f64
                        + (0..*cols)
                            .map(|c| w[r * cols + c] as f64 * h[c])
                            .sum::<f64>();
                    if last {
                        s
                    } else {
                        s.tanh()
                    }
                })
                .collect();
        }
        h
    }
}
