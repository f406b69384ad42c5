//! Selecting tasks: the pool file, task selectors (`train`, `unseen`, `ROBOT:GROUND,…`) and
//! a task's rows in a blob's embedding tables.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// Loads the pool at `path`, or the default pool.
pub fn load_pool(path: Option<&Path>) -> Result<strider_sim::family::Pool> {
    Ok(match path {
        Some(p) => strider_sim::family::Pool::load(p)?,
        None => strider_sim::family::Pool::load_default()?,
    })
}

/// Expands task selectors into task names.
pub fn resolve_tasks(
    pool: &strider_sim::family::Pool,
    selectors: &[String],
) -> Result<Vec<strider_sim::family::Task>> {
    let mut out = Vec::new();
    for s in selectors {
        match s.as_str() {
            "train" | "unseen" => out.extend(pool.split(s).map_err(anyhow::Error::msg)?),
            list => {
                for t in list.split(',').filter(|t| !t.is_empty()) {
                    out.push(pool.task(t).map_err(anyhow::Error::msg)?);
                }
            }
        }
    }
    if out.is_empty() {
        bail!("no tasks selected");
    }
    Ok(out)
}

/// A task's robot and ground rows in a blob's embedding tables.
pub fn task_ids(
    policy: &strider_runtime::blob::Policy<'_>,
    task: &strider_sim::family::Task,
) -> Result<(u16, u16)> {
    let robot = policy
        .robot_id(&task.robot.name)
        .with_context(|| format!("the blob has no robot `{}`", task.robot.name))?;
    // On a course the first stretch's ground (its name is the blob's row).
    let ground_name = task.course.first().map_or(&task.ground.name, |s| &s.ground);
    let ground = policy
        .ground_id(ground_name)
        .with_context(|| format!("the blob has no ground `{ground_name}`"))?;
    let joints = task.robot.num_joints();
    match policy.manifest.graph_of_robot(robot) {
        Some(g) if g.action_dim == joints => Ok((robot, ground)),
        Some(g) => bail!(
            "the blob drives `{}` with {} joints, the task's robot has {joints}",
            task.robot.name,
            g.action_dim
        ),
        None => bail!("the blob has no graph for robot `{}`", task.robot.name),
    }
}

/// The blob's ground row along a course (a task's `course`), from each stretch's start (the
/// first from −∞); empty on a uniform ground.
pub fn course_ids(
    policy: &strider_runtime::blob::Policy<'_>,
    course: &[strider_sim::family::Stretch],
) -> Result<Vec<(f64, u16)>> {
    course
        .iter()
        .map(|s| {
            let id = policy
                .ground_id(&s.ground)
                .with_context(|| format!("the blob has no ground `{}`", s.ground))?;
            Ok((s.x_start, id))
        })
        .collect()
}
