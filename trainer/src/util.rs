//! Small helpers shared by the subcommands: atomic file writes and pool loading.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, flushed,
/// then renamed over the target, so a reader never sees a half-written file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    let mut f =
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("writing {}", tmp.display()))?;
    drop(f);
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
    Ok(())
}

/// Loads the pool at `path`, or the default pool.
pub fn load_pool(path: Option<&Path>) -> Result<strider_sim::family::Pool> {
    Ok(match path {
        Some(p) => strider_sim::family::Pool::load(p)?,
        None => strider_sim::family::Pool::load_default()?,
    })
}

/// Reads a policy blob file.
pub fn read_blob(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

/// Validates a blob read from `path` (named in the error).
pub fn policy_of<'a>(path: &Path, bytes: &'a [u8]) -> Result<strider_runtime::blob::Policy<'a>> {
    strider_runtime::blob::Policy::from_bytes(bytes)
        .map_err(|e| anyhow::anyhow!("{}: invalid policy blob: {e}", path.display()))
}

/// A task's robot and ground rows in a blob's embedding tables.
pub fn task_ids(
    policy: &strider_runtime::blob::Policy<'_>,
    task: &strider_sim::family::Task,
) -> Result<(u16, u16)> {
    let robot = policy
        .robot_id(&task.robot.name)
        .with_context(|| format!("the blob has no robot `{}`", task.robot.name))?;
    let ground = policy
        .ground_id(&task.ground.name)
        .with_context(|| format!("the blob has no ground `{}`", task.ground.name))?;
    Ok((robot, ground))
}
