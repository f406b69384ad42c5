//! Evaluation: runs an exported blob through the **runtime's** forward pass
//! (deterministic actions: the Gaussian mean, clamped) in the simulator, per task.

use anyhow::{Context, Result};
use rayon::prelude::*;
use strider_runtime::blob::{Policy, ANY_ROW};
use strider_runtime::model::{forward, Workspace};
use strider_sim::env::{Env, EnvConfig};

pub use strider_sim::env::EVAL_SEED;

/// One episode with the runtime's forward pass: (return, length). On a terrain course
/// (`course` non-empty: [`crate::tasks::course_ids`]) the ground row is the stretch's under
/// the torso at each step.
pub fn episode(
    policy: &Policy<'_>,
    env: &mut Env,
    robot: u16,
    ground: u16,
    course: &[(f64, u16)],
) -> Result<(f64, usize)> {
    let mut ws = Box::new(Workspace::new());
    let mut obs = env.reset();
    let mut ret = 0.0;
    let mut a = vec![0.0f32; env.action_dim()];
    loop {
        let o: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let ground = strider_sim::ground::row_at(course, env.state().qpos[0], ground);
        forward(policy, &mut ws, &o, robot, ground, &mut a)
            .map_err(|e| anyhow::anyhow!("runtime forward: {e}"))?;
        let act: Vec<f64> = a.iter().map(|&v| v as f64).collect();
        let info = env.step(&act)?;
        ret += info.reward;
        obs = env.observation();
        if info.end.is_some() {
            return Ok((ret, env.steps()));
        }
    }
}

/// One task's evaluation.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TaskEval {
    /// `ROBOT:GROUND`.
    pub task: String,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Its standard deviation over the episodes.
    pub std_return: f64,
    /// Mean episode length.
    pub mean_length: f64,
    /// Episodes run.
    pub episodes: usize,
}

/// Which embedding rows an evaluation reads: the task's, or a blob's `any` rows (trained
/// by embedding dropout, `[ppo] embed_dropout`) for the robot, the ground or both — what
/// the policy does when it is not told them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Rows {
    /// The task's robot and ground rows.
    #[default]
    Task,
    /// The `any` robot row with the task's ground row.
    AnyRobot,
    /// The task's robot row with the `any` ground row.
    AnyGround,
    /// Both `any` rows.
    Any,
}

impl Rows {
    /// The rows of a task whose own are `(robot, ground)`; its course's ground rows are
    /// replaced in place.
    fn apply(
        self,
        policy: &Policy<'_>,
        (robot, ground): (u16, u16),
        course: &mut [(f64, u16)],
    ) -> Result<(u16, u16)> {
        let any = |id: Option<u16>, table: &str| {
            id.with_context(|| {
                format!(
                    "the blob has no `{}` {table} row (a policy trained with [ppo] embed_dropout has one)",
                    ANY_ROW
                )
            })
        };
        let robot = match self {
            Rows::AnyRobot | Rows::Any => any(policy.robot_id(ANY_ROW), "robot")?,
            _ => robot,
        };
        if let Rows::AnyGround | Rows::Any = self {
            let g = any(policy.ground_id(ANY_ROW), "ground")?;
            course.iter_mut().for_each(|s| s.1 = g);
            return Ok((robot, g));
        }
        Ok((robot, ground))
    }
}

/// Evaluates `policy` on `tasks`, `episodes` each (episode `k` seeded `seed + k`), on all
/// cores; results in task order.
pub fn evaluate(
    policy: &Policy<'_>,
    tasks: &[strider_sim::family::Task],
    episodes: usize,
    seed: u64,
) -> Result<Vec<TaskEval>> {
    evaluate_rows(policy, tasks, episodes, seed, Rows::Task)
}

/// [`evaluate`] reading the embedding rows `rows` chooses.
pub fn evaluate_rows(
    policy: &Policy<'_>,
    tasks: &[strider_sim::family::Task],
    episodes: usize,
    seed: u64,
    rows: Rows,
) -> Result<Vec<TaskEval>> {
    let jobs: Vec<(usize, usize)> = (0..tasks.len())
        .flat_map(|t| (0..episodes).map(move |e| (t, e)))
        .collect();
    let results: Vec<Result<(usize, f64, usize)>> = jobs
        .par_iter()
        .map(|&(t, e)| {
            let task = &tasks[t];
            let ids = crate::tasks::task_ids(policy, task)?;
            let mut course = crate::tasks::course_ids(policy, &task.course)?;
            let (robot, ground) = rows.apply(policy, ids, &mut course)?;
            let mut env = Env::new(
                &task.robot,
                &task.ground,
                EnvConfig::of(&task.robot),
                seed + e as u64,
            );
            let (r, l) = episode(policy, &mut env, robot, ground, &course)?;
            Ok((t, r, l))
        })
        .collect();
    let mut per: Vec<Vec<(f64, usize)>> = vec![Vec::new(); tasks.len()];
    for r in results {
        let (t, ret, len) = r?;
        per[t].push((ret, len));
    }
    Ok(tasks
        .iter()
        .zip(&per)
        .map(|(t, eps)| {
            let n = eps.len().max(1) as f64;
            let mean = eps.iter().map(|e| e.0).sum::<f64>() / n;
            let std = (eps.iter().map(|e| (e.0 - mean).powi(2)).sum::<f64>() / n).sqrt();
            let len = eps.iter().map(|e| e.1 as f64).sum::<f64>() / n;
            TaskEval {
                task: t.name.clone(),
                mean_return: mean,
                std_return: std,
                mean_length: len,
                episodes: eps.len(),
            }
        })
        .collect())
}
