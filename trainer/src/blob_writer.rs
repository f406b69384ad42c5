//! Building policy blobs from the trainer's side: the manifest from a robot's graph and the
//! pool's names, and random-weight blobs for benchmarks and tests. The format itself is the
//! runtime's (`strider_runtime::blob`); nothing here re-derives it.

use anyhow::{anyhow, bail, Context, Result};
use rand::{Rng, SeedableRng};
use strider_runtime::blob::{
    encode, encoded_len, manifest_tensors, required_tensors, Activation, Architecture,
    EstimatorSpec, ExtraGraph, GraphSpec, Manifest, ModelKind, Named, Policy, Role, MAX_GRAPHS,
    MAX_LAYERS,
};
use strider_sim::robot::RobotDesc;

/// The action limits every exported blob carries, per joint: ±1, the actuators' control
/// range (`ctrl_range`), which the simulator's motors scale by their gear.
pub const ACTION_LIMIT: f32 = 1.0;

/// The control period a blob for `robot` carries, µs: its rules' frame skip × its physics
/// step (Hopper-v5's and Walker2d-v5's 4 × 2 ms, HalfCheetah-v5's 5 × 10 ms).
pub fn control_period_us(robot: &RobotDesc) -> u32 {
    let env = strider_sim::env::EnvConfig::of(robot);
    (env.control_period(robot) * 1e6).round() as u32
}

/// A network shape.
#[derive(Clone, Debug)]
pub struct Shape {
    /// Model kind.
    pub kind: ModelKind,
    /// GNN width H.
    pub hidden: u16,
    /// GNN rounds T.
    pub rounds: u8,
    /// Hidden layer widths of the head / MLP.
    pub layers: Vec<u16>,
    /// Robot embedding width.
    pub robot_embed: u16,
    /// Ground embedding width.
    pub env_embed: u16,
    /// Dense layers of each GNN round's feature update (1: GraphSAGE's single layer).
    pub update_layers: u8,
    /// Node embedding width (GNN; 0: none).
    pub node_embed: u16,
}

impl Shape {
    /// The paper-size GNN-embedding: H 64, T 3, embeddings 16 + 16, head `[64]`.
    pub fn gnn_paper() -> Self {
        Shape {
            kind: ModelKind::GnnEmbedding,
            hidden: 64,
            rounds: 3,
            layers: vec![64],
            robot_embed: 16,
            env_embed: 16,
            update_layers: 1,
            node_embed: 0,
        }
    }
    /// The compact GNN-embedding: H 32, T 2, embeddings 16 + 16, head `[32]`.
    pub fn gnn_compact() -> Self {
        Shape {
            kind: ModelKind::GnnEmbedding,
            hidden: 32,
            rounds: 2,
            layers: vec![32],
            robot_embed: 16,
            env_embed: 16,
            update_layers: 1,
            node_embed: 0,
        }
    }
    /// CleanRL's PPO MLP: 64 × 64 tanh.
    pub fn mlp() -> Self {
        Shape {
            kind: ModelKind::Mlp,
            hidden: 0,
            rounds: 0,
            layers: vec![64, 64],
            robot_embed: 0,
            env_embed: 0,
            update_layers: 1,
            node_embed: 0,
        }
    }
}

/// The robot graph in the blob's byte form.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GraphBytes {
    kinds: Vec<u8>,
    edges: Vec<u8>,
    slots: Vec<u8>,
}

impl GraphBytes {
    /// From a robot description (the runtime's layout, via `RobotDesc::graph`).
    pub fn of(robot: &RobotDesc) -> Self {
        let g = robot.graph();
        GraphBytes {
            kinds: g
                .nodes
                .iter()
                .map(|k| matches!(k, strider_runtime::graph::NodeKind::Joint) as u8)
                .collect(),
            edges: g
                .edges
                .iter()
                .flat_map(|&(a, b)| [a as u8, b as u8])
                .collect(),
            slots: g
                .slots
                .iter()
                .flat_map(|s| s.iter().map(|x| x.map_or(255, |i| i as u8)))
                .collect(),
        }
    }
    /// From edges and per-node slots.
    pub fn from_parts(
        edges: &[(usize, usize)],
        slots: &[[Option<usize>; strider_runtime::graph::NODE_OBS_DIM]],
    ) -> Self {
        GraphBytes {
            kinds: (0..slots.len()).map(|n| (n > 0) as u8).collect(),
            edges: edges
                .iter()
                .flat_map(|&(a, b)| [a as u8, b as u8])
                .collect(),
            slots: slots
                .iter()
                .flat_map(|s| s.iter().map(|x| x.map_or(255, |i| i as u8)))
                .collect(),
        }
    }

    /// As the blob stores it.
    pub fn spec(&self) -> GraphSpec<'_> {
        GraphSpec {
            kinds: &self.kinds,
            edges: &self.edges,
            slots: &self.slots,
        }
    }
}

/// The architecture of `shape` for a robot with `joints` hinges.
pub fn architecture(shape: &Shape, joints: usize) -> Result<Architecture> {
    let mut layers = heapless::Vec::<u16, MAX_LAYERS>::new();
    for &l in &shape.layers {
        layers
            .push(l)
            .map_err(|_| anyhow!("at most {MAX_LAYERS} hidden layers"))?;
    }
    let gnn = shape.kind == ModelKind::GnnEmbedding;
    Ok(Architecture {
        model: shape.kind,
        activation: Activation::Tanh,
        obs_dim: strider_runtime::graph::flat_obs_len(joints) as u16,
        action_dim: joints as u16,
        hidden: if gnn { shape.hidden } else { 0 },
        rounds: if gnn { shape.rounds } else { 0 },
        robot_embed: if shape.kind.uses_robot() {
            shape.robot_embed
        } else {
            0
        },
        env_embed: if shape.kind.uses_env() {
            shape.env_embed
        } else {
            0
        },
        layers,
        update_layers: if gnn { shape.update_layers.max(1) } else { 1 },
        node_embed: if gnn { shape.node_embed } else { 0 },
    })
}

/// Everything a blob holds besides the architecture.
pub struct BlobParts<'a> {
    /// Robot names, by id.
    pub robots: &'a [String],
    /// Ground names, by id.
    pub grounds: &'a [String],
    /// Normaliser clip.
    pub obs_clip: f32,
    /// Normaliser epsilon.
    pub obs_eps: f32,
    /// Control period, µs.
    pub control_period_us: u32,
    /// Free text.
    pub note: &'a str,
}

/// Encodes a blob; `values` in `required_tensors` order, weights row-major.
pub fn build_blob(
    arch: &Architecture,
    graph: &GraphBytes,
    parts: &BlobParts<'_>,
    values: &[Vec<f32>],
) -> Result<Vec<u8>> {
    build_blob_of_graphs(
        arch,
        &[(graph, parts.control_period_us)],
        &[],
        parts,
        values,
    )
}

/// Encodes a blob of one or more robot graphs: `graphs[0]` is the architecture's (its
/// period `parts.control_period_us`), the others each with their control period, and
/// `robot_graph` the graph of each robot (empty for one graph). `values` in
/// `manifest_tensors` order, weights row-major.
pub fn build_blob_of_graphs(
    arch: &Architecture,
    graphs: &[(&GraphBytes, u32)],
    robot_graph: &[u8],
    parts: &BlobParts<'_>,
    values: &[Vec<f32>],
) -> Result<Vec<u8>> {
    let manifest = manifest_of(arch, graphs, robot_graph, parts)?;
    encode_blob(&manifest, values)
}

/// The manifest of a blob of `graphs` (see [`build_blob_of_graphs`]), its tensor table
/// left for the encoder.
fn manifest_of<'a>(
    arch: &Architecture,
    graphs: &[(&'a GraphBytes, u32)],
    robot_graph: &'a [u8],
    parts: &BlobParts<'a>,
) -> Result<Manifest<'a>> {
    let Some(&(graph, _)) = graphs.first() else {
        bail!("a blob needs a robot graph");
    };
    let mut extra_graphs = heapless::Vec::new();
    for &(g, control_period_us) in &graphs[1..] {
        extra_graphs
            .push(ExtraGraph {
                graph: g.spec(),
                control_period_us,
            })
            .map_err(|_| anyhow!("at most {MAX_GRAPHS} robot graphs in a blob"))?;
    }
    let mut robots = heapless::Vec::new();
    for (i, n) in parts.robots.iter().enumerate() {
        robots
            .push(Named {
                id: i as u16,
                name: n,
            })
            .map_err(|_| anyhow!("too many robots for a blob"))?;
    }
    let mut grounds = heapless::Vec::new();
    for (i, n) in parts.grounds.iter().enumerate() {
        grounds
            .push(Named {
                id: i as u16,
                name: n,
            })
            .map_err(|_| anyhow!("too many grounds for a blob"))?;
    }
    Ok(Manifest {
        arch: arch.clone(),
        graph: graph.spec(),
        robots,
        grounds,
        obs_clip: parts.obs_clip,
        obs_eps: parts.obs_eps,
        control_period_us: parts.control_period_us,
        note: parts.note,
        tensors: heapless::Vec::new(),
        extra_graphs,
        robot_graph,
        estimator: None,
    })
}

/// `policy` with the ground estimator `spec` whose layers' weights and biases are
/// `estimator` (in order, weights row-major): the same manifest and tensors, format
/// version 5. An estimator the policy already has is replaced.
pub fn with_estimator(
    policy: &Policy<'_>,
    spec: EstimatorSpec,
    estimator: &[Vec<f32>],
) -> Result<Vec<u8>> {
    let mut manifest = policy.manifest.clone();
    manifest.estimator = None;
    let mut values = Vec::new();
    for (role, rows, cols) in manifest_tensors(&manifest) {
        let mut v = vec![0.0f32; rows as usize * cols as usize];
        policy
            .logical_values(role, &mut v)
            .with_context(|| format!("the blob lacks tensor {role:?}"))?;
        values.push(v);
    }
    values.extend(estimator.iter().cloned());
    manifest.estimator = Some(spec);
    encode_blob(&manifest, &values)
}

/// The blob of `manifest` with `values` in `manifest_tensors` order, weights row-major.
fn encode_blob(manifest: &Manifest<'_>, values: &[Vec<f32>]) -> Result<Vec<u8>> {
    let len = encoded_len(manifest).map_err(|e| anyhow!("{e}"))?;
    let mut out = vec![0u8; len];
    let refs: Vec<&[f32]> = values.iter().map(|v| v.as_slice()).collect();
    let n = encode(manifest, &refs, &mut out).map_err(|e| anyhow!("{e}"))?;
    out.truncate(n);
    Ok(out)
}

/// Random (Xavier-like) values for `tensors`: unit normalisers and ±1 action limits.
fn random_values(tensors: &[(Role, u16, u16)], seed: u64) -> Vec<Vec<f32>> {
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    tensors
        .iter()
        .map(|&(role, rows, cols)| {
            let n = rows as usize * cols as usize;
            match role {
                Role::ObsMean | Role::GraphObsMean(_) => vec![0.0; n],
                Role::ObsVar | Role::GraphObsVar(_) => vec![1.0; n],
                Role::ActionLow | Role::GraphActionLow(_) => vec![-ACTION_LIMIT; n],
                Role::ActionHigh | Role::GraphActionHigh(_) => vec![ACTION_LIMIT; n],
                _ => {
                    let s = 1.0 / (cols.max(1) as f32).sqrt();
                    (0..n).map(|_| rng.random_range(-s..s)).collect()
                }
            }
        })
        .collect()
}

/// A GNN blob with random weights for robots of several skeletons (format version 3): one
/// graph per distinct graph and control period among `robots`, in first-seen order (graph 0
/// the first robot's), each robot driven with its own.
pub fn random_mixed_blob(
    robots: &[(String, RobotDesc)],
    shape: &Shape,
    grounds: &[String],
    seed: u64,
) -> Result<Vec<u8>> {
    let mut graphs: Vec<(GraphBytes, u32)> = Vec::new();
    let mut robot_graph = Vec::with_capacity(robots.len());
    for (_, r) in robots {
        let (g, period) = (GraphBytes::of(r), control_period_us(r));
        let index = match graphs.iter().position(|(h, p)| *h == g && *p == period) {
            Some(i) => i,
            None => {
                graphs.push((g, period));
                graphs.len() - 1
            }
        };
        robot_graph.push(index as u8);
    }
    let Some((first, period0)) = graphs.first() else {
        bail!("a blob needs a robot");
    };
    let arch = architecture(shape, first.kinds.len().saturating_sub(1))?;
    let names: Vec<String> = robots.iter().map(|(n, _)| n.clone()).collect();
    let parts = BlobParts {
        robots: &names,
        grounds,
        obs_clip: 10.0,
        obs_eps: 1e-8,
        control_period_us: *period0,
        note: "random weights",
    };
    let refs: Vec<(&GraphBytes, u32)> = graphs.iter().map(|(g, p)| (g, *p)).collect();
    let robot_graph = if graphs.len() > 1 {
        robot_graph
    } else {
        Vec::new()
    };
    let tensors = manifest_tensors(&manifest_of(&arch, &refs, &robot_graph, &parts)?);
    let values = random_values(&tensors, seed);
    build_blob_of_graphs(&arch, &refs, &robot_graph, &parts, &values)
}

/// A blob with random (Xavier-like) weights, unit normaliser and ±1 action limits.
pub fn random_blob(
    robot: &RobotDesc,
    shape: &Shape,
    robots: &[String],
    grounds: &[String],
    seed: u64,
) -> Result<Vec<u8>> {
    let arch = architecture(shape, robot.num_joints())?;
    let values = random_values(&required_tensors(&arch, robots.len(), grounds.len()), seed);
    let parts = BlobParts {
        robots,
        grounds,
        obs_clip: 10.0,
        obs_eps: 1e-8,
        control_period_us: control_period_us(robot),
        note: "random weights",
    };
    build_blob(&arch, &GraphBytes::of(robot), &parts, &values)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each skeleton's blob carries its own control period: MuJoCo's timestep × Gymnasium's
    /// frame skip.
    #[test]
    fn the_control_period_follows_the_skeleton() {
        let dir = strider_sim::data::data_dir().join("mjcf");
        for (model, period) in [
            ("hopper.xml", 8_000),
            ("walker2d_v5.xml", 8_000),
            ("half_cheetah.xml", 50_000),
        ] {
            let robot = strider_sim::mjcf::import_file(&dir.join(model))
                .expect("model")
                .robot;
            assert_eq!(control_period_us(&robot), period, "{model}");
        }
    }
}

#[cfg(test)]
mod mixed_tests {
    use super::*;
    use strider_runtime::blob::Policy;
    use strider_runtime::controller::{Controller, ControllerConfig};
    use strider_runtime::model::{forward, ForwardError, Workspace};
    use strider_runtime::protocol::{Message, NodeState};

    /// The three reference models, as robots `hopper`, `walker` and `cheetah`.
    fn skeletons() -> Vec<(String, RobotDesc)> {
        let dir = strider_sim::data::data_dir().join("mjcf");
        [
            ("hopper", "hopper.xml"),
            ("walker", "walker2d_v5.xml"),
            ("cheetah", "half_cheetah.xml"),
        ]
        .iter()
        .map(|(name, model)| {
            let robot = strider_sim::mjcf::import_file(&dir.join(model))
                .expect("model")
                .robot;
            (name.to_string(), robot)
        })
        .collect()
    }

    fn mixed() -> Vec<u8> {
        let grounds = ["concrete".to_string()];
        random_mixed_blob(&skeletons(), &Shape::gnn_compact(), &grounds, 3).expect("blob")
    }

    /// A blob of three skeletons is version 3, gives each robot its own graph, observation
    /// length and control period, and runs each; a blob of one skeleton stays version 1.
    #[test]
    fn a_mixed_blob_gives_each_robot_its_graph() {
        let bytes = mixed();
        let p = Policy::from_bytes(&bytes).expect("valid");
        assert_eq!(p.format_version(), 3);
        let m = &p.manifest;
        let view = |r| m.graph_of_robot(r).expect("graph");
        let shape = |r| {
            let v = view(r);
            (v.index, v.obs_dim, v.action_dim, v.control_period_us)
        };
        assert_eq!(shape(0), (0, 11, 3, 8_000));
        assert_eq!(shape(1), (1, 17, 6, 8_000));
        assert_eq!(shape(2), (2, 17, 6, 50_000));
        let mut ws = Box::new(Workspace::new());
        let mut action = [0.0f32; 16];
        for (robot, obs_len) in [(0u16, 11), (1, 17), (2, 17)] {
            let obs = vec![0.1f32; obs_len];
            let n = forward(&p, &mut ws, &obs, robot, 0, &mut action).expect("forward");
            assert_eq!(n, view(robot).action_dim);
            assert!(action[..n].iter().all(|a| a.is_finite() && a.abs() <= 1.0));
        }
        let err = forward(&p, &mut ws, &[0.1; 11], 1, 0, &mut action).unwrap_err();
        assert_eq!(err, ForwardError::ObsLength { got: 11, want: 17 });
        let err = forward(&p, &mut ws, &[0.1; 11], 3, 0, &mut action).unwrap_err();
        assert_eq!(err, ForwardError::UnknownRobot(3));
        let grounds = ["concrete".to_string()];
        let one = random_mixed_blob(&skeletons()[..1], &Shape::gnn_compact(), &grounds, 3);
        assert_eq!(
            Policy::from_bytes(&one.expect("blob"))
                .expect("valid")
                .format_version(),
            1
        );
    }

    /// A robot → graph table that names a missing graph is refused by the encoder, and a
    /// cut or flipped byte of a version-3 blob by the decoder.
    #[test]
    fn a_bad_mixed_blob_is_refused() {
        let robots = skeletons();
        let arch = architecture(&Shape::gnn_compact(), 3).expect("arch");
        let graphs: Vec<GraphBytes> = robots[..2].iter().map(|(_, r)| GraphBytes::of(r)).collect();
        let names: Vec<String> = robots[..2].iter().map(|(n, _)| n.clone()).collect();
        let parts = BlobParts {
            robots: &names,
            grounds: &["concrete".to_string()],
            obs_clip: 10.0,
            obs_eps: 1e-8,
            control_period_us: 8_000,
            note: "",
        };
        let refs = [(&graphs[0], 8_000), (&graphs[1], 8_000)];
        let err = build_blob_of_graphs(&arch, &refs, &[0, 2], &parts, &[]).unwrap_err();
        assert!(
            err.to_string()
                .contains("names a graph that does not exist"),
            "{err}"
        );
        let mut bytes = mixed();
        assert!(Policy::from_bytes(&bytes[..bytes.len() - 1]).is_err());
        bytes[40] ^= 0x10;
        assert!(Policy::from_bytes(&bytes).is_err());
    }

    /// A task that moves the controller to another skeleton restarts it as at boot: Ready
    /// (reported), the new graph's period, and commands for the new robot's joints once its
    /// sensors arrive.
    #[test]
    fn a_task_switch_to_another_skeleton_restarts_the_controller() {
        let bytes = mixed();
        let p = Policy::from_bytes(&bytes).expect("valid");
        let mut ctrl = Box::new(Controller::new(p, ControllerConfig::for_period(8_000), 0));
        let sensors = |ctrl: &mut Controller<'_>, joints: u8, now: u64| {
            for joint in 0..joints {
                let (angle, velocity) = (0.0, 0.0);
                ctrl.on_message(
                    Message::JointSensor {
                        joint,
                        angle,
                        velocity,
                    },
                    now,
                );
            }
            ctrl.on_message(Message::BasePose { z: 1.0, pitch: 0.0 }, now);
            ctrl.on_message(Message::BaseVelocity { vx: 0.0, vz: 0.0 }, now);
            ctrl.on_message(Message::BaseRate { pitch_rate: 0.0 }, now);
        };
        let drain = |ctrl: &mut Controller<'_>, now: u64| {
            let mut out = Vec::new();
            while let Some(m) = ctrl.poll(now) {
                out.push(m);
            }
            out
        };
        let select = |robot| Message::TaskSelect { robot, ground: 0 };
        ctrl.on_message(select(0), 0);
        sensors(&mut ctrl, 3, 0);
        let sent = drain(&mut ctrl, 0);
        assert_eq!(ctrl.state(), NodeState::Running);
        let commanded = |sent: &[Message]| {
            let mut joints: Vec<u8> = sent
                .iter()
                .filter_map(|m| match m {
                    Message::Command { joint, .. } => Some(*joint),
                    _ => None,
                })
                .collect();
            joints.dedup();
            joints.sort();
            joints.dedup();
            joints.len()
        };
        assert_eq!(commanded(&sent), 3);
        ctrl.on_message(select(2), 1_000);
        assert_eq!(ctrl.state(), NodeState::Ready);
        assert_eq!(ctrl.period_us(), 50_000);
        let sent = drain(&mut ctrl, 1_000);
        assert!(sent.iter().any(|m| matches!(
            m,
            Message::Status {
                state: NodeState::Ready,
                ..
            }
        )));
        // The timer ticks at once on the switch, then every 50 ms.
        sensors(&mut ctrl, 6, 51_000);
        let sent = drain(&mut ctrl, 51_000);
        assert_eq!(ctrl.state(), NodeState::Running, "{sent:?}");
        assert_eq!(commanded(&sent), 6);
    }
}
