//! What the command-line test files share: running `strider` as a user would, from the
//! repository root, and fresh temporary directories.
#![allow(dead_code)] // each test file uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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
