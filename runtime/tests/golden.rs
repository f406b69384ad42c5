//! Golden vectors: fixed blobs and inputs whose action bits are recorded in
//! `tests/data/golden-*.txt`, so a change of the forward pass's bits on the host shows. The
//! same blobs run on the Cortex-M4F firmware under QEMU, whose boot-time probe vectors
//! (`model::probe_input`) `trainer/tests/hil.rs` checks bit for bit against the host. Regenerate (only after an intended
//! change of the forward pass) with `STRIDER_REGEN_GOLDEN=1 cargo test -p strider-runtime --test golden`.

mod common;

use std::path::PathBuf;
use strider_runtime::blob::{ModelKind, Policy};
use strider_runtime::model::{forward, Workspace};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// Deterministic inputs without an RNG: observation `k` of case `c`.
pub fn golden_input(case: usize, obs_dim: usize) -> (Vec<f32>, u16, u16) {
    let obs = (0..obs_dim)
        .map(|k| ((case * 31 + k * 7) % 23) as f32 * 0.173 - 1.9)
        .collect();
    ((obs), (case % 5) as u16, (case % 3) as u16)
}

fn check(name: &str, kind: ModelKind, hidden: u16, rounds: u8, layers: &[u16], embed: u16) {
    check_with_update(name, kind, (hidden, rounds, 1, 0), layers, embed)
}

/// [`check`] of a GNN whose rounds' feature update has `update_layers` layers and whose
/// nodes have `node_embed`-wide embedding rows.
fn check_with_update(
    name: &str,
    kind: ModelKind,
    (hidden, rounds, update_layers, node_embed): (u16, u8, u8, u16),
    layers: &[u16],
    embed: u16,
) {
    let blob_path = data(&format!("golden-{name}.blob"));
    let txt_path = data(&format!("golden-{name}.txt"));
    if std::env::var("STRIDER_REGEN_GOLDEN").is_ok() {
        let r = common::random_gnn_policy(
            kind,
            3,
            (hidden, rounds),
            layers,
            embed,
            false,
            2026,
            (update_layers, node_embed),
        );
        std::fs::write(&blob_path, &r.blob).expect("write blob");
    }
    let blob =
        std::fs::read(&blob_path).expect("golden blob (regenerate with STRIDER_REGEN_GOLDEN=1)");
    let p = Policy::from_bytes(&blob).expect("valid golden blob");
    let mut ws = Workspace::new();
    let mut lines = Vec::new();
    for case in 0..32 {
        let (obs, robot, ground) = golden_input(case, p.manifest.arch.obs_dim as usize);
        let mut a = [0.0f32; 3];
        forward(&p, &mut ws, &obs, robot, ground, &mut a).expect("forward");
        lines.push(format!(
            "{case} {robot} {ground} {}",
            a.iter()
                .map(|x| format!("{:08x}", x.to_bits()))
                .collect::<Vec<_>>()
                .join(" ")
        ));
    }
    let ours = lines.join("\n") + "\n";
    if std::env::var("STRIDER_REGEN_GOLDEN").is_ok() {
        std::fs::write(&txt_path, &ours).expect("write vectors");
    }
    let want = std::fs::read_to_string(&txt_path).expect("golden vectors");
    assert_eq!(ours, want, "{name}: action bits changed");
}

#[test]
fn golden_gnn_paper_size() {
    check("gnn-paper", ModelKind::GnnEmbedding, 64, 3, &[64], 16);
}

#[test]
fn golden_gnn_compact() {
    check("gnn-compact", ModelKind::GnnEmbedding, 32, 2, &[32], 16);
}

#[test]
fn golden_mlp() {
    check("mlp", ModelKind::Mlp, 0, 0, &[64, 64], 0);
}

/// The paper's FeatureUpdate MLP (two layers per round): a version-2 blob.
#[test]
fn golden_gnn_feature_mlp() {
    check_with_update(
        "gnn-feature-mlp",
        ModelKind::GnnEmbedding,
        (32, 2, 2, 0),
        &[32],
        16,
    );
}

/// Node embeddings (eight values per node): a version-4 blob.
#[test]
fn golden_gnn_node_embed() {
    check_with_update(
        "gnn-node-embed",
        ModelKind::GnnEmbedding,
        (32, 2, 1, 8),
        &[32],
        16,
    );
}
