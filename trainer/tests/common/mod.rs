//! What the command-line test files share: running `strider` as a user would, from the
//! repository root, reading what it printed, fresh temporary directories, and one tiny
//! trained policy blob.
#![allow(dead_code)] // each test file uses its own subset

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;

/// The `strider` binary under test.
pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_strider")
}

/// The repository root (configs and data paths are relative to it).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs `strider ARGS` from the repository root.
pub fn strider(args: &[&str]) -> Output {
    Command::new(exe())
        .args(args)
        .current_dir(root())
        .output()
        .expect("runs")
}

/// Its stdout, after asserting success (the failure shows its stderr).
pub fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// An empty temporary directory path for `name` (not created), unique per test process.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strider-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Its stdout.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Its stderr.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Its stdout as JSON, after asserting success.
pub fn json(o: &Output) -> serde_json::Value {
    serde_json::from_str(&ok(o)).expect("json")
}

/// [`temp_dir`], created.
pub fn dir(name: &str) -> PathBuf {
    let d = temp_dir(name);
    std::fs::create_dir_all(&d).expect("dir");
    d
}

/// A compact GNN-embedding over the training split after two iterations (4,096 env steps),
/// trained once per test binary: for tests of what runs a blob, not of what it learnt.
pub fn compact_gnn_blob() -> &'static Path {
    static BLOB: OnceLock<PathBuf> = OnceLock::new();
    BLOB.get_or_init(|| {
        let out = dir("compact-gnn");
        ok(&strider(&[
            "train",
            "--config",
            "configs/gnn-compact.toml",
            "--steps",
            "4096",
            "--out",
            out.to_str().expect("utf8"),
            "--quiet",
        ]));
        out.join("policy.blob")
    })
}

/// Starts `cmd` (stdout piped) and returns it with what its first stderr line says after
/// `prefix` (asserted: a server announcing its address); the rest of stderr is drained.
pub fn spawn_announcing(cmd: &mut Command, prefix: &str) -> (Child, String) {
    let mut c = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts");
    let mut err = BufReader::new(c.stderr.take().expect("stderr"));
    let mut line = String::new();
    err.read_line(&mut line).expect("first line");
    let said = line
        .trim()
        .strip_prefix(prefix)
        .unwrap_or_else(|| panic!("expected `{prefix}…`, got: {line}"))
        .to_string();
    std::thread::spawn(move || {
        let _ = std::io::copy(&mut err, &mut std::io::sink());
    });
    (c, said)
}
