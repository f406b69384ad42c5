//! `strider bench …`: speed measured against a comparator in the same run.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::time::Instant;
use strider_sim::batch::{env_seed, Batch};
use strider_sim::env::EnvConfig;

/// Benchmarks.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env-steps/s of the default Hopper with random actions and resets, one thread and all
    /// cores, next to MuJoCo's `mj_step` measured in the same run when the `mujoco` Python
    /// package is installed.
    Sim(SimBenchArgs),
}

/// Options of `bench sim`.
#[derive(Args)]
pub struct SimBenchArgs {
    /// Env steps per measurement.
    #[arg(long, default_value_t = 60_000)]
    steps: usize,
    /// Environments stepped in lock-step (as a rollout does).
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Skip the MuJoCo comparator.
    #[arg(long)]
    no_mujoco: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs a bench subcommand.
pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Sim(a) => bench_sim(a),
    }
}

struct Measured {
    steps_per_s: f64,
    episodes: usize,
}

/// Steps a batch of the reference Hopper with uniform random actions in a rayon pool of
/// `threads` threads.
fn measure(threads: usize, envs: usize, steps: usize) -> Result<Measured> {
    let pool = strider_sim::family::Pool::load_default()?;
    let base = pool.family.robots[0].1.clone();
    let ground = strider_sim::ground::GroundDesc::mujoco_default();
    let tp = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the thread pool")?;
    tp.install(|| {
        let worlds = vec![(base, ground); envs];
        let mut batch = Batch::new(&worlds, &EnvConfig::default(), 1);
        let mut rngs: Vec<_> = (0..envs)
            .map(|i| rand::rngs::SmallRng::seed_from_u64(env_seed(7, i)))
            .collect();
        let rounds = steps.div_ceil(envs);
        let mut episodes = 0;
        let t = Instant::now();
        for _ in 0..rounds {
            let actions: Vec<Vec<f64>> = rngs
                .iter_mut()
                .map(|r| (0..3).map(|_| r.random_range(-1.0..1.0)).collect())
                .collect();
            let out = batch
                .step(&actions)
                .map_err(|(i, e)| anyhow::anyhow!("env {i}: {e}"))?;
            episodes += out.iter().filter(|s| s.finished.is_some()).count();
        }
        let dt = t.elapsed().as_secs_f64();
        Ok(Measured {
            steps_per_s: (rounds * envs) as f64 / dt,
            episodes,
        })
    })
}

/// MuJoCo's Hopper-v5 `mj_step` × frame_skip 4 with random controls and resets, on one
/// core, through the `mujoco` Python package, if installed.
fn measure_mujoco(steps: usize) -> Option<f64> {
    let xml = strider_sim::family::default_pool_path()
        .parent()?
        .join("mjcf/hopper.xml");
    let script = format!(
        r#"
import time, mujoco, numpy as np
m = mujoco.MjModel.from_xml_path({xml:?}); d = mujoco.MjData(m)
rng = np.random.default_rng(0); n = {steps}
t = time.perf_counter()
for i in range(n):
    d.ctrl[:] = rng.uniform(-1, 1, 3)
    for _ in range(4): mujoco.mj_step(m, d)
    if d.qpos[1] <= 0.7 or abs(d.qpos[2]) >= 0.2:
        mujoco.mj_resetData(m, d)
print(n / (time.perf_counter() - t))
"#,
        xml = xml.display().to_string()
    );
    let out = std::process::Command::new("python3")
        .args(["-c", &script])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    String::from_utf8(out.stdout).ok()?.trim().parse().ok()
}

fn bench_sim(a: SimBenchArgs) -> Result<()> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let one = measure(1, a.envs, a.steps)?;
    let all = measure(cores, a.envs, a.steps)?;
    let mujoco = if a.no_mujoco { None } else { measure_mujoco(a.steps / 4) };
    let anchor = 14_000.0;
    let out = json!({
        "env_steps_per_s_1thread": one.steps_per_s.round(),
        "env_steps_per_s_all": all.steps_per_s.round(),
        "threads_all": cores,
        "scaling_all_vs_1thread": all.steps_per_s / one.steps_per_s,
        "physics_steps_per_s_1thread": (one.steps_per_s * 4.0).round(),
        "episodes_1thread": one.episodes,
        "mean_episode_len_1thread": (a.steps as f64) / one.episodes.max(1) as f64,
        "envs": a.envs,
        "steps": a.steps,
        "mujoco_env_steps_per_s_1thread": mujoco.map(|m| m.round()),
        "mujoco_source": if mujoco.is_some() { "measured now (python mujoco, mj_step x4)" } else { "not measured: anchor figure 14000 from shared/reference/anchors.md" },
        "ratio_1thread_vs_mujoco": one.steps_per_s / mujoco.unwrap_or(anchor),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "strider sim, Hopper-v5 random actions: {:.0} env-steps/s on 1 thread, {:.0} on {} threads ({:.2}x); MuJoCo {} → ratio {:.2}",
            one.steps_per_s,
            all.steps_per_s,
            cores,
            all.steps_per_s / one.steps_per_s,
            mujoco.map(|m| format!("{m:.0} env-steps/s (measured now)")).unwrap_or_else(|| "14000 env-steps/s (anchor, not measured)".into()),
            one.steps_per_s / mujoco.unwrap_or(anchor)
        );
    }
    Ok(())
}
