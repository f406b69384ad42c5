//! The policy into the runtime's blob and back: [`Model::export`] writes the trained policy
//! (normaliser, GNN rounds or MLP, head, embeddings, log-std) with the manifest built from
//! the robot's graph; [`Model::import_policy`] loads a blob's policy into a parameter vector
//! (few-shot adaptation starts from it).

use super::{Model, Spec};
use crate::blob_writer::ACTION_LIMIT;
use strider_runtime::blob::{ModelKind, Policy};

impl Spec {
    /// The blob's shape of this network (what its manifest's architecture records).
    pub fn shape(&self) -> crate::blob_writer::Shape {
        crate::blob_writer::Shape {
            kind: self.kind,
            hidden: self.hidden as u16,
            rounds: self.rounds as u8,
            layers: self.layers.iter().map(|&l| l as u16).collect(),
            robot_embed: self.robot_embed as u16,
            env_embed: self.env_embed as u16,
            update_layers: self.update_layers as u8,
            node_embed: self.ne() as u16,
        }
    }
}

/// The observation normaliser as the runtime applies it:
/// `clamp((o − mean) / sqrt(var + eps), ±clip)`.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsNorm {
    /// Mean per observation value.
    pub mean: Vec<f32>,
    /// Variance per observation value.
    pub var: Vec<f32>,
    /// Clip after standardising.
    pub clip: f32,
    /// Epsilon under the square root.
    pub eps: f32,
}

impl ObsNorm {
    /// Normalises one raw observation, exactly as the runtime does in f32.
    pub fn apply(&self, raw: &[f32], out: &mut [f32]) {
        for (i, (o, &x)) in out.iter_mut().zip(raw).enumerate() {
            let z = (x - self.mean[i]) / (self.var[i] + self.eps).sqrt();
            *o = z.clamp(-self.clip, self.clip);
        }
    }
}

impl Model {
    /// Loads a blob's policy network into `p` (the inverse of [`Model::export`]): the
    /// embedding rows it has (this model may have more robots: those rows are left), the
    /// policy trunk's weights and biases. The value trunk and `log σ` are not in a blob.
    pub fn import_policy(&self, p: &mut [f32], policy: &Policy<'_>) -> anyhow::Result<()> {
        use strider_runtime::blob::Role;
        let s = &self.spec;
        let a = &policy.manifest.arch;
        anyhow::ensure!(
            a.model == s.kind
                && (s.kind != ModelKind::GnnEmbedding
                    || (a.hidden as usize == s.hidden
                        && a.rounds as usize == s.rounds
                        && a.update_layers as usize == s.update_layers
                        && a.node_embed as usize == s.ne()))
                && a.layers.iter().map(|&l| l as usize).eq(s.layers.iter().copied())
                && a.action_dim as usize == s.joints
                && (!s.kind.uses_robot() || a.robot_embed as usize == s.robot_embed)
                && (!s.kind.uses_env() || a.env_embed as usize == s.env_embed),
            "the blob's network ({:?}, hidden {}, rounds {}, layers {:?}) is not this model's ({:?}, hidden {}, rounds {}, layers {:?})",
            a.model, a.hidden, a.rounds, a.layers, s.kind, s.hidden, s.rounds, s.layers
        );
        let tensor = |role: Role| {
            policy
                .tensor(role)
                .ok_or_else(|| anyhow::anyhow!("the blob has no {role:?} tensor"))
        };
        let (re, ee) = (s.re(), s.ee());
        if s.kind.uses_robot() {
            let t = tensor(Role::RobotEmbedding)?;
            let n = (policy.manifest.robots.len() * re).min(s.robots * re);
            for i in 0..n {
                p[self.layout.robot_emb + i] = t.get(i);
            }
        }
        if s.kind.uses_env() {
            let t = tensor(Role::EnvEmbedding)?;
            let n = (policy.manifest.grounds.len() * ee).min(s.grounds * ee);
            for i in 0..n {
                p[self.layout.env_emb + i] = t.get(i);
            }
        }
        if s.ne() > 0 {
            // The rows of the blob's graph that is this model's.
            let mine = crate::blob_writer::GraphBytes::from_parts(&s.edges, &s.slots);
            let g = (0..policy.manifest.graph_count())
                .find(|&g| {
                    policy
                        .manifest
                        .graph_view(g)
                        .is_some_and(|v| v.graph == mine.spec())
                })
                .ok_or_else(|| anyhow::anyhow!("the blob has no graph of this model's robot"))?;
            let t = tensor(Role::NodeEmbedding(g as u8))?;
            let rows = self.node_rows_of_graph();
            anyhow::ensure!(
                t.len() == rows.len(),
                "NodeEmbedding({g}): not this graph's size"
            );
            for (i, at) in rows.enumerate() {
                p[at] = t.get(i);
            }
        }
        let trunk = &self.layout.policy;
        let layers = trunk
            .rounds
            .iter()
            .zip(&trunk.update)
            .enumerate()
            .flat_map(|(r, (first, rest))| {
                let r = r as u8;
                std::iter::once((Role::RoundWeight(r), Role::RoundBias(r), first)).chain(
                    rest.iter().enumerate().map(move |(k, d)| {
                        let k = k as u8 + 1;
                        (Role::RoundLayerWeight(r, k), Role::RoundLayerBias(r, k), d)
                    }),
                )
            })
            .chain(
                self.layout
                    .policy
                    .head
                    .iter()
                    .enumerate()
                    .map(|(l, d)| (Role::LayerWeight(l as u8), Role::LayerBias(l as u8), d)),
            );
        for (wr, br, d) in layers {
            let (w, b) = (tensor(wr)?, tensor(br)?);
            let (rows, cols) = (d.outputs, d.inputs);
            anyhow::ensure!(
                w.len() == rows.div_ceil(4) * 4 * cols && b.len() == rows,
                "{wr:?}: shape differs from the model's [{rows} × {cols}]"
            );
            // Blocked by four outputs: W[r][c] sits at ((r / 4) · cols + c) · 4 + r % 4.
            for r in 0..rows {
                for c in 0..cols {
                    p[d.w + r * cols + c] = w.get(((r / 4) * cols + c) * 4 + r % 4);
                }
                p[d.b + r] = b.get(r);
            }
        }
        Ok(())
    }

    /// Writes the policy (not the value net) into a runtime blob.
    pub fn export(
        &self,
        p: &[f32],
        norm: &ObsNorm,
        robots: &[String],
        grounds: &[String],
        control_period_us: u32,
        note: &str,
    ) -> anyhow::Result<Vec<u8>> {
        let names = (robots, grounds);
        Model::export_skeletons(p, &[(self, norm, control_period_us)], &[], names, note)
    }

    /// Writes one policy of several skeletons into a blob: `skeletons[k]` is skeleton `k`'s
    /// model ([`Model::with_graph`] of the first's layout), normaliser and control period,
    /// `robot_graph` each robot's skeleton (empty for one skeleton). The first skeleton's
    /// graph is the blob's architecture graph, the others its further graphs.
    pub fn export_skeletons(
        p: &[f32],
        skeletons: &[(&Model, &ObsNorm, u32)],
        robot_graph: &[u8],
        (robots, grounds): (&[String], &[String]),
        note: &str,
    ) -> anyhow::Result<Vec<u8>> {
        use crate::blob_writer::{architecture, build_blob_of_graphs, BlobParts, GraphBytes};
        let Some(&(first, norm, control_period_us)) = skeletons.first() else {
            anyhow::bail!("export: no skeleton");
        };
        let s = &first.spec;
        anyhow::ensure!(
            robots.len() == s.robots && grounds.len() == s.grounds,
            "export: {} robot and {} ground names for a model of {} and {}",
            robots.len(),
            grounds.len(),
            s.robots,
            s.grounds
        );
        let arch = architecture(&s.shape(), s.joints)?;
        let mut values: Vec<Vec<f32>> = vec![norm.mean.clone(), norm.var.clone()];
        let (re, ee) = (s.re(), s.ee());
        if s.kind.uses_robot() {
            values.push(p[first.layout.robot_emb..first.layout.robot_emb + s.robots * re].to_vec());
        }
        if s.kind.uses_env() {
            values.push(p[first.layout.env_emb..first.layout.env_emb + s.grounds * ee].to_vec());
        }
        for d in first.layout.policy_layers() {
            values.push(d.weight(p).to_vec());
            values.push(d.bias(p).to_vec());
        }
        values.push(vec![-ACTION_LIMIT; s.joints]);
        values.push(vec![ACTION_LIMIT; s.joints]);
        // Each further graph's normaliser and action limits (`manifest_tensors`' order).
        for &(m, norm, _) in &skeletons[1..] {
            let joints = m.spec.joints;
            values.extend([
                norm.mean.clone(),
                norm.var.clone(),
                vec![-ACTION_LIMIT; joints],
                vec![ACTION_LIMIT; joints],
            ]);
        }
        // Each graph's node embedding rows (version 4).
        for &(m, _, _) in skeletons.iter().filter(|_| s.ne() > 0) {
            values.push(p[m.node_rows_of_graph()].to_vec());
        }
        let graphs: Vec<(GraphBytes, u32)> = skeletons
            .iter()
            .map(|&(m, _, period)| (GraphBytes::from_parts(&m.spec.edges, &m.spec.slots), period))
            .collect();
        let refs: Vec<(&GraphBytes, u32)> = graphs.iter().map(|(g, period)| (g, *period)).collect();
        let parts = BlobParts {
            robots,
            grounds,
            obs_clip: norm.clip,
            obs_eps: norm.eps,
            control_period_us,
            note,
        };
        build_blob_of_graphs(&arch, &refs, robot_graph, &parts, &values)
    }
}
