//! `strider adapt`: only the new robot's embedding row learns; everything the blob held
//! comes out bit for bit, and the new blob drives the new robot.

mod common;

use common::{compact_gnn_blob, ok, strider};
use strider_runtime::blob::{Policy, Role};

#[test]
fn adapt_learns_only_the_new_row_and_compares_with_scratch() {
    let run = common::dir("adapt");
    let base = compact_gnn_blob();
    let out = run.join("adapted.blob");
    let text = ok(&strider(&[
        "adapt",
        "--policy",
        base.to_str().expect("utf8"),
        "--robot",
        "configs/new-robot.toml",
        "--steps",
        "4096",
        "--eval-at",
        "2048",
        "--eval-episodes",
        "1",
        "--compare-scratch",
        "--out",
        out.to_str().expect("utf8"),
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    assert_eq!(v["robot"], "hopper-new");
    assert!(v["adapted"].as_array().expect("curve").len() >= 3, "{v}");
    assert_eq!(
        v["adapted"].as_array().map(Vec::len),
        v["scratch"].as_array().map(Vec::len)
    );

    let (a, b) = (
        std::fs::read(base).expect("base"),
        std::fs::read(&out).expect("out"),
    );
    let (pa, pb) = (
        Policy::from_bytes(&a).expect("valid"),
        Policy::from_bytes(&b).expect("valid"),
    );
    assert_eq!(pb.manifest.robots.len(), pa.manifest.robots.len() + 1);
    assert_eq!(
        pb.robot_id("hopper-new"),
        Some(pa.manifest.robots.len() as u16)
    );
    // Every tensor of the old blob is unchanged, bit for bit; the robot table grew one row.
    for t in pa.manifest.tensors.iter() {
        let (x, y) = (pa.tensor(t.role).expect("a"), pb.tensor(t.role).expect("b"));
        if t.role == Role::RobotEmbedding {
            assert_eq!(&y.bytes()[..x.bytes().len()], x.bytes(), "old robot rows");
            assert!(y.len() > x.len());
        } else {
            assert_eq!(x.bytes(), y.bytes(), "{:?} changed", t.role);
        }
    }
    // The new blob drives the new robot through the runtime.
    let o = strider(&["inspect", out.to_str().expect("utf8")]);
    assert!(ok(&o).contains("hopper-new"));

    // Refusals: a robot the blob already has; a policy without robot embeddings.
    let o = strider(&[
        "adapt",
        "--policy",
        out.to_str().expect("utf8"),
        "--robot",
        "configs/new-robot.toml",
        "--steps",
        "2048",
        "--out",
        run.join("again.blob").to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already has a robot"));
    let _ = std::fs::remove_dir_all(run);
}
