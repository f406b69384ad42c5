//! `strider._strider`: the native half of the Python package. It holds strider's simulator
//! worlds (one, or a batch stepped across cores without the GIL) and runs policy blobs
//! through the runtime's forward pass; `strider/__init__.py` wraps them as Gymnasium
//! environments and a `Policy` class. Every error is a Python exception carrying the Rust
//! side's message.

mod bus;

use pyo3::exceptions::{PyIOError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;
use std::path::PathBuf;
use strider_runtime::blob::{ModelKind, Policy as BlobPolicy, Role};
use strider_runtime::model::{forward, Workspace};
use strider_sim::env::{Env as SimEnv, EnvConfig, StepInfo};
use strider_sim::family::{Pool, Task};

pub(crate) fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// The pool file given, or the one shipped with strider.
fn load_pool(pool: Option<PathBuf>) -> PyResult<Pool> {
    match pool {
        Some(p) => Pool::load(&p),
        None => Pool::load_default(),
    }
    .map_err(value_error)
}

/// The tasks a selector names: `train`, `unseen`, or `ROBOT:GROUND`.
fn tasks_of(pool: &Pool, selector: &str) -> PyResult<Vec<Task>> {
    match selector {
        "train" | "unseen" => pool.split(selector).map_err(value_error),
        name => Ok(vec![pool.task(name).map_err(value_error)?]),
    }
}

/// A step's reward terms and flags as Python values.
fn info_dict<'py>(py: Python<'py>, s: &StepInfo) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("reward_forward", s.reward_forward)?;
    d.set_item("reward_ctrl", s.reward_ctrl)?;
    d.set_item("reward_survive", s.reward_survive)?;
    d.set_item("x_velocity", s.x_velocity)?;
    d.set_item("x_position", s.x_position)?;
    if let Some(end) = s.end {
        d.set_item("end", end.as_str())?;
    }
    Ok(d)
}

/// What `step` returns to Python: (observation, reward, terminated, truncated, info).
type Transition<'py> = (Vec<f64>, f64, bool, bool, Bound<'py, PyDict>);

/// One world step of a batch: (observation, reward, terminated, truncated, reward terms).
type BatchTransition = (Vec<f64>, f64, bool, bool, [f64; 5]);

/// A tensor as Python receives it: (role, rows, cols, row-major values).
type TensorValues = (String, usize, usize, Vec<f32>);

/// One world with Gymnasium Hopper-v5's rules.
#[pyclass(module = "strider._strider")]
struct Env {
    env: SimEnv,
    task: Task,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (task, pool=None))]
    fn new(task: &str, pool: Option<PathBuf>) -> PyResult<Self> {
        let pool = load_pool(pool)?;
        let task = pool.task(task).map_err(value_error)?;
        let env = SimEnv::new(&task.robot, &task.ground, EnvConfig::of(&task.robot), 0);
        Ok(Env { env, task })
    }

    /// Seeds the reset noise: the next reset is episode 0 of `seed` (as `strider eval`'s
    /// episode seeded `seed`).
    fn seed(&mut self, seed: u64) {
        self.env.seed(seed);
    }

    /// Resets with noise; the observation.
    fn reset(&mut self) -> Vec<f64> {
        self.env.reset()
    }

    /// One control step: (observation, reward, terminated, truncated, info).
    fn step<'py>(&mut self, py: Python<'py>, action: Vec<f64>) -> PyResult<Transition<'py>> {
        let s = self.env.step(&action).map_err(value_error)?;
        let info = info_dict(py, &s)?;
        Ok((
            self.env.observation(),
            s.reward,
            s.terminated,
            s.truncated,
            info,
        ))
    }

    /// The actuators' control ranges, `[[low, high], …]`.
    fn ctrl_ranges(&self) -> Vec<[f64; 2]> {
        self.env.world().ctrl_ranges().to_vec()
    }

    /// The sensor messages of the current state (one per joint, then the base), as a
    /// robot sends them each control period: dicts for `encode_can`.
    fn sensor_messages<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        strider_sim::hil::sensor_frames(&self.env)
            .iter()
            .map(|m| bus::message_dict(py, m))
            .collect()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.env.action_dim()
    }

    #[getter]
    fn task(&self) -> String {
        self.task.name.clone()
    }

    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.env.config().max_episode_steps
    }
}

/// Many worlds, stepped in parallel on all cores with the GIL released; each with its own
/// seed. Autoreset is the caller's (`strider.VecEnv`, Gymnasium's next-step mode).
#[pyclass(module = "strider._strider")]
struct Batch {
    envs: Vec<SimEnv>,
    tasks: Vec<String>,
}

#[pymethods]
impl Batch {
    /// `tasks`: one selector per world, or one for all (`train` and `unseen` cycle through
    /// their tasks).
    #[new]
    #[pyo3(signature = (tasks, num_envs, pool=None))]
    fn new(tasks: Vec<String>, num_envs: usize, pool: Option<PathBuf>) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(value_error("num_envs must be at least 1"));
        }
        let pool = load_pool(pool)?;
        let mut all = Vec::new();
        for t in &tasks {
            all.extend(tasks_of(&pool, t)?);
        }
        if all.is_empty() {
            return Err(value_error("no tasks given"));
        }
        let joints = all[0].robot.num_joints();
        if all.iter().any(|t| t.robot.num_joints() != joints) {
            return Err(value_error(
                "all tasks of a batch need the same number of joints",
            ));
        }
        let chosen: Vec<&Task> = (0..num_envs).map(|i| &all[i % all.len()]).collect();
        Ok(Batch {
            envs: chosen
                .iter()
                .map(|t| SimEnv::new(&t.robot, &t.ground, EnvConfig::of(&t.robot), 0))
                .collect(),
            tasks: chosen.iter().map(|t| t.name.clone()).collect(),
        })
    }

    /// Seeds world `i`'s reset noise.
    fn seed(&mut self, i: usize, seed: u64) -> PyResult<()> {
        self.envs
            .get_mut(i)
            .ok_or_else(|| value_error(format!("no world {i}")))?
            .seed(seed);
        Ok(())
    }

    /// Resets world `i`; its observation.
    fn reset(&mut self, i: usize) -> PyResult<Vec<f64>> {
        Ok(self
            .envs
            .get_mut(i)
            .ok_or_else(|| value_error(format!("no world {i}")))?
            .reset())
    }

    /// Steps the worlds whose `mask` entry is true with their action (`actions` is
    /// `[num_envs × action_dim]`, row-major), in parallel; the others are left as they are.
    /// Returns per world (observation, reward, terminated, truncated, reward terms
    /// `[forward, ctrl, survive, x_velocity, x_position]`).
    fn step(
        &mut self,
        py: Python<'_>,
        actions: Vec<f64>,
        mask: Vec<bool>,
    ) -> PyResult<Vec<BatchTransition>> {
        let n = self.envs.len();
        let a = self.envs.first().map_or(0, SimEnv::action_dim);
        if actions.len() != n * a || mask.len() != n {
            return Err(value_error(format!(
                "actions must be {n} × {a} values and mask {n} flags; got {} and {}",
                actions.len(),
                mask.len()
            )));
        }
        let results: Vec<Result<_, String>> = py.allow_threads(|| {
            self.envs
                .par_iter_mut()
                .zip(actions.par_chunks(a.max(1)))
                .zip(mask.par_iter())
                .enumerate()
                .map(|(i, ((env, act), &on))| {
                    if !on {
                        return Ok((env.observation(), 0.0, false, false, [0.0; 5]));
                    }
                    let s = env.step(act).map_err(|e| format!("world {i}: {e}"))?;
                    let terms = [
                        s.reward_forward,
                        s.reward_ctrl,
                        s.reward_survive,
                        s.x_velocity,
                        s.x_position,
                    ];
                    Ok((
                        env.observation(),
                        s.reward,
                        s.terminated,
                        s.truncated,
                        terms,
                    ))
                })
                .collect()
        });
        results
            .into_iter()
            .map(|r| r.map_err(value_error))
            .collect()
    }

    /// The task of each world.
    #[getter]
    fn tasks(&self) -> Vec<String> {
        self.tasks.clone()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.envs.first().map_or(0, SimEnv::obs_dim)
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.envs.first().map_or(0, SimEnv::action_dim)
    }

    /// The first world's control ranges (every world's, as they share a skeleton).
    fn ctrl_ranges(&self) -> Vec<[f64; 2]> {
        self.envs
            .first()
            .map_or_else(Vec::new, |e| e.world().ctrl_ranges().to_vec())
    }
}

type Parsed<'a> = BlobPolicy<'a>;

self_cell::self_cell!(
    /// A blob's bytes and the policy read from them (validated once, at load).
    struct PolicyCell {
        owner: Vec<u8>,
        #[not_covariant]
        dependent: Parsed,
    }
);

/// A policy blob, validated at load; actions through the runtime's forward pass.
#[pyclass(module = "strider._strider")]
struct Policy {
    cell: PolicyCell,
    workspace: Box<Workspace>,
}

impl Policy {
    /// Runs `f` on the validated policy.
    fn with<R>(&self, f: impl FnOnce(&BlobPolicy<'_>) -> R) -> R {
        self.cell.with_dependent(|_, p| f(p))
    }
}

/// The embedding rows of `task` (`ROBOT:GROUND`) in `p`'s tables (0 where unused).
fn rows_of(p: &BlobPolicy<'_>, task: &str) -> PyResult<(u16, u16)> {
    let (robot, ground) = task
        .split_once(':')
        .ok_or_else(|| value_error(format!("task `{task}` is not of the form ROBOT:GROUND")))?;
    let m = &p.manifest;
    let find = |names: &[strider_runtime::blob::Named<'_>], name: &str, used: bool, what: &str| {
        if !used {
            return Ok(0);
        }
        names
            .iter()
            .find(|n| n.name == name)
            .map(|n| n.id)
            .ok_or_else(|| value_error(format!("{what} `{name}` is not in the policy's table")))
    };
    Ok((
        find(&m.robots, robot, m.arch.model.uses_robot(), "robot")?,
        find(&m.grounds, ground, m.arch.model.uses_env(), "ground")?,
    ))
}

#[pymethods]
impl Policy {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        let bytes = std::fs::read(&path)
            .map_err(|e| PyIOError::new_err(format!("cannot read {}: {e}", path.display())))?;
        let cell = PolicyCell::try_new(bytes, |b| {
            BlobPolicy::from_bytes(b)
                .map_err(|e| value_error(format!("{}: invalid policy blob: {e}", path.display())))
        })?;
        Ok(Policy {
            cell,
            workspace: Box::new(Workspace::new()),
        })
    }

    /// The deterministic action for the raw observation `obs` on `task` (`ROBOT:GROUND`),
    /// computed in f32 exactly as the controller does.
    fn act(&mut self, obs: Vec<f64>, task: &str) -> PyResult<Vec<f32>> {
        let ws = &mut self.workspace;
        self.cell.with_dependent(|_, p| {
            let (robot, ground) = rows_of(p, task)?;
            let o: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
            let mut a = vec![0.0f32; p.manifest.arch.action_dim as usize];
            forward(p, ws, &o, robot, ground, &mut a).map_err(value_error)?;
            Ok(a)
        })
    }

    /// The embedding rows `(robot, ground)` of `task` (`ROBOT:GROUND`), as a TaskSelect
    /// message carries them.
    fn rows(&self, task: &str) -> PyResult<(u16, u16)> {
        self.with(|p| rows_of(p, task))
    }

    /// The manifest as a dict.
    fn manifest<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.with(|p| {
            let m = &p.manifest;
            let a = &m.arch;
            let d = PyDict::new(py);
            d.set_item("format_version", p.format_version())?;
            d.set_item("model", format!("{:?}", a.model))?;
            d.set_item(
                "method",
                match a.model {
                    ModelKind::GnnEmbedding => "gnn-embedding",
                    ModelKind::Mlp => "mlp",
                    ModelKind::MlpRobotEmbedding => "hcp-i",
                    ModelKind::MlpEmbedding => "mlp-embedding",
                },
            )?;
            d.set_item("obs_dim", a.obs_dim)?;
            d.set_item("action_dim", a.action_dim)?;
            d.set_item("hidden", a.hidden)?;
            d.set_item("rounds", a.rounds)?;
            d.set_item("update_layers", a.update_layers)?;
            d.set_item("robot_embed", a.robot_embed)?;
            d.set_item("env_embed", a.env_embed)?;
            d.set_item("layers", a.layers.to_vec())?;
            d.set_item(
                "robots",
                m.robots.iter().map(|r| r.name).collect::<Vec<_>>(),
            )?;
            d.set_item(
                "grounds",
                m.grounds.iter().map(|g| g.name).collect::<Vec<_>>(),
            )?;
            // Lists of ints (a Vec<u8> would become Python bytes).
            let ints = |b: &[u8]| b.iter().map(|&v| u16::from(v)).collect::<Vec<_>>();
            d.set_item("edges", ints(m.graph.edges))?;
            d.set_item("slots", ints(m.graph.slots))?;
            d.set_item("obs_clip", m.obs_clip)?;
            d.set_item("obs_eps", m.obs_eps)?;
            d.set_item("control_period_us", m.control_period_us)?;
            d.set_item("note", m.note)?;
            let estimator = match &m.estimator {
                Some(e) => {
                    let g = PyDict::new(py);
                    g.set_item("window", e.window)?;
                    g.set_item("hidden", e.hidden.to_vec())?;
                    g.set_item("smoothing", e.smoothing)?;
                    Some(g)
                }
                None => None,
            };
            d.set_item("ground_estimator", estimator)?;
            d.set_item("crc32", p.crc())?;
            Ok(d)
        })
    }

    /// Every tensor by role name (`ObsMean`, `RoundWeight(0)`, …): (rows, cols, values),
    /// weights as logical row-major `[out][in]` (the blob's four-output blocking undone).
    fn tensors(&self) -> PyResult<Vec<TensorValues>> {
        self.with(|p| {
            let mut out = Vec::new();
            for t in &p.manifest.tensors {
                let view = p
                    .tensor(t.role)
                    .ok_or_else(|| value_error(format!("tensor {:?} missing", t.role)))?;
                let (rows, cols) = (t.rows as usize, t.cols as usize);
                let weight = matches!(
                    t.role,
                    Role::RoundWeight(_) | Role::LayerWeight(_) | Role::RoundLayerWeight(..)
                );
                let values: Vec<f32> = (0..rows * cols)
                    .map(|i| {
                        if weight {
                            let (r, c) = (i / cols, i % cols);
                            view.get(((r / 4) * cols + c) * 4 + r % 4)
                        } else {
                            view.get(i)
                        }
                    })
                    .collect();
                out.push((format!("{:?}", t.role), rows, cols, values));
            }
            Ok(out)
        })
    }
}

/// The extension module.
#[pymodule]
fn _strider(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<Batch>()?;
    m.add_class::<Policy>()?;
    m.add_class::<bus::Controller>()?;
    m.add_function(wrap_pyfunction!(bus::py_encode_can, m)?)?;
    m.add_function(wrap_pyfunction!(bus::py_decode_can, m)?)?;
    m.add("EVAL_SEED", strider_sim::env::EVAL_SEED)?;
    Ok(())
}
