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
    /// Control-step latency of the runtime (sensor messages in, policy, commands out) and
    /// multiply-accumulates per step, for the paper-size and the compact GNN-embedding.
    Runtime(RuntimeBenchArgs),
    /// End-to-end PPO speed (rollout + update) for the PPO MLP (CleanRL hyper-parameters,
    /// one Hopper) and GNN-embedding paper-size and compact (the 20 training tasks), on one
    /// thread and on all cores, with the update's GFLOP/s next to a same-run sgemm peak
    /// (measured before, around every all-threads run and after) and the two-thread
    /// update's time per phase and thread.
    Train(TrainBenchArgs),
    /// Instructions per control step of the firmware on an emulated Cortex-M4F (QEMU
    /// mps2-an386, `-icount`), for the paper-size and the compact GNN-embedding and the PPO
    /// MLP, with MACs, instructions per MAC and the flash/RAM footprints, next to the cycle
    /// budgets of a 168 MHz part and the host runtime's latency measured in the same run.
    Firmware(FirmwareBenchArgs),
}

/// Options of `bench firmware`.
#[derive(Args)]
pub struct FirmwareBenchArgs {
    /// The firmware ELF (default: the one `cargo build --release` in runtime/firmware writes).
    #[arg(long)]
    firmware: Option<std::path::PathBuf>,
    /// HIL episodes per configuration (the policies are random, so episodes are short).
    #[arg(long, default_value_t = 3)]
    episodes: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Options of `bench train`.
#[derive(Args)]
pub struct TrainBenchArgs {
    /// Measured PPO iterations per configuration (after one warm-up iteration).
    #[arg(long, default_value_t = 3)]
    iterations: u64,
    /// Alternating repetitions (1 thread, all threads); medians are reported (this machine's
    /// speed drifts between runs).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Measure only these configurations (`mlp`, `gnn_paper`, `gnn_compact`; repeatable);
    /// all three by default.
    #[arg(long = "only", value_parser = ["mlp", "gnn_paper", "gnn_compact"])]
    only: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// The per-field median of JSON objects with numeric fields.
fn median_object(runs: &[serde_json::Value]) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    if let Some(first) = runs.first().and_then(|v| v.as_object()) {
        for k in first.keys() {
            let vals: Vec<f64> = runs.iter().filter_map(|r| r[k].as_f64()).collect();
            out.insert(k.clone(), json!(median(vals)));
        }
    }
    serde_json::Value::Object(out)
}

/// Options of `bench runtime`.
#[derive(Args)]
pub struct RuntimeBenchArgs {
    /// Control steps measured per configuration.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Options of `bench sim`.
#[derive(Args)]
pub struct SimBenchArgs {
    /// Env steps per measurement.
    #[arg(long, default_value_t = 40_000)]
    steps: usize,
    /// Alternating repetitions of the 1-thread and all-cores measurements; medians are
    /// reported (this machine's speed drifts between runs).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Environments, split into one contiguous chunk per thread (as a rollout runs).
    #[arg(long, default_value_t = 16)]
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
        BenchCommand::Runtime(a) => bench_runtime(a),
        BenchCommand::Train(a) => bench_train(a),
        BenchCommand::Firmware(a) => bench_firmware(a),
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
        let rounds = steps.div_ceil(envs);
        let t = Instant::now();
        // As a rollout runs: each thread steps its chunk of environments for the whole run.
        let per_chunk = batch.par_chunks(|chunk| -> Result<usize> {
            let mut rngs: Vec<_> = chunk
                .iter()
                .map(|s| rand::rngs::SmallRng::seed_from_u64(env_seed(7, s.index)))
                .collect();
            let mut episodes = 0;
            let mut action = [0.0f64; 3];
            for _ in 0..rounds {
                for (slot, rng) in chunk.iter_mut().zip(&mut rngs) {
                    action
                        .iter_mut()
                        .for_each(|a| *a = rng.random_range(-1.0..1.0));
                    let out = slot
                        .step(&action)
                        .map_err(|e| anyhow::anyhow!("env {}: {e}", slot.index))?;
                    episodes += out.finished.is_some() as usize;
                }
            }
            Ok(episodes)
        });
        let dt = t.elapsed().as_secs_f64();
        let mut episodes = 0;
        for r in per_chunk {
            episodes += r?;
        }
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn bench_sim(a: SimBenchArgs) -> Result<()> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let repeats = a.repeats.max(1);
    let (mut one, mut all, mut ratio, mut mujoco) = (vec![], vec![], vec![], vec![]);
    let mut episodes = 0;
    for r in 0..repeats {
        let m1 = measure(1, a.envs, a.steps)?;
        let ma = measure(cores, a.envs, a.steps)?;
        episodes = m1.episodes;
        ratio.push(ma.steps_per_s / m1.steps_per_s);
        one.push(m1.steps_per_s);
        all.push(ma.steps_per_s);
        if !a.no_mujoco {
            if let Some(m) = measure_mujoco(a.steps / 2) {
                mujoco.push(m);
            }
        }
        if !a.json {
            eprintln!(
                "  run {}/{repeats}: {:.0} env-steps/s on 1 thread, {:.0} on {cores}{}",
                r + 1,
                m1.steps_per_s,
                ma.steps_per_s,
                mujoco
                    .last()
                    .map(|m| format!(", MuJoCo {m:.0}"))
                    .unwrap_or_default()
            );
        }
    }
    let (one_m, all_m) = (median(one.clone()), median(all.clone()));
    let mj = if mujoco.is_empty() {
        None
    } else {
        Some(median(mujoco.clone()))
    };
    let anchor = 14_000.0;
    let out = json!({
        "env_steps_per_s_1thread": one_m.round(),
        "env_steps_per_s_all": all_m.round(),
        "threads_all": cores,
        "scaling_all_vs_1thread": median(ratio),
        "physics_steps_per_s_1thread": (one_m * 4.0).round(),
        "runs_1thread": one.iter().map(|x| x.round()).collect::<Vec<_>>(),
        "runs_all": all.iter().map(|x| x.round()).collect::<Vec<_>>(),
        "episodes_per_run_1thread": episodes,
        "mean_episode_len": (a.steps as f64) / episodes.max(1) as f64,
        "envs": a.envs,
        "steps_per_run": a.steps,
        "mujoco_env_steps_per_s_1thread": mj.map(|m| m.round()),
        "mujoco_source": if mj.is_some() { "measured in this run: python mujoco, mj_step x frame_skip 4, random controls, resets" } else { "not measured (no python mujoco): anchor 14000 from shared/reference/anchors.md" },
        "ratio_1thread_vs_mujoco": one_m / mj.unwrap_or(anchor),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "strider sim, Hopper-v5 random actions (median of {repeats}): {:.0} env-steps/s on 1 thread, {:.0} on {} threads ({:.2}x); MuJoCo {} → {:.2}x MuJoCo",
            one_m,
            all_m,
            cores,
            out["scaling_all_vs_1thread"].as_f64().unwrap_or(f64::NAN),
            mj.map(|m| format!("{m:.0} env-steps/s (measured now)")).unwrap_or_else(|| "14000 env-steps/s (anchor, not measured)".into()),
            one_m / mj.unwrap_or(anchor)
        );
    }
    Ok(())
}

fn quantile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// One configuration: per-step latency of the full controller step and of the forward pass
/// alone.
fn runtime_config(blob: &[u8], steps: usize) -> Result<serde_json::Value> {
    use strider_runtime::blob::Policy;
    use strider_runtime::controller::{Controller, ControllerConfig};
    use strider_runtime::model::{forward, macs, Workspace};
    use strider_runtime::protocol::Message;
    let policy = Policy::from_bytes(blob).map_err(|e| anyhow::anyhow!("{e}"))?;
    let period = policy.manifest.control_period_us as u64;
    let mut cfg = ControllerConfig::for_period(period as u32);
    cfg.heartbeat_us = 0;
    let mut c = Box::new(Controller::new(policy.clone(), cfg, 0));
    c.on_message(
        Message::TaskSelect {
            robot: 3,
            ground: 1,
        },
        0,
    );
    let mut step_ns = Vec::with_capacity(steps);
    let mut commands = 0usize;
    for s in 0..steps + 200 {
        let now = s as u64 * period;
        let x = s as f32 * 0.01;
        let t = Instant::now();
        for j in 0..3u8 {
            c.on_message(
                Message::JointSensor {
                    joint: j,
                    angle: -0.3 * (x + j as f32).sin(),
                    velocity: (x * 3.0).cos(),
                },
                now,
            );
        }
        c.on_message(
            Message::BasePose {
                z: 1.2 + 0.05 * x.sin(),
                pitch: 0.05 * x.cos(),
            },
            now,
        );
        c.on_message(
            Message::BaseVelocity {
                vx: 1.0,
                vz: 0.1 * x.sin(),
            },
            now,
        );
        c.on_message(
            Message::BaseRate {
                pitch_rate: 0.2 * x.cos(),
            },
            now,
        );
        while let Some(m) = c.poll(now) {
            commands += matches!(m, Message::Command { .. }) as usize;
        }
        let dt = t.elapsed().as_nanos() as u64;
        if s >= 200 {
            step_ns.push(dt);
        }
    }
    if c.counters().policy_ticks as usize != steps + 200 {
        anyhow::bail!(
            "the controller did not run the policy every step ({:?})",
            c.counters()
        );
    }
    let mut ws = Box::new(Workspace::new());
    let obs = [
        1.2f32, 0.01, -0.2, -0.4, 0.1, 0.8, -0.1, 0.2, 1.5, -2.0, 0.4,
    ];
    let mut fwd_ns = Vec::with_capacity(steps);
    let mut a = [0.0f32; 3];
    for _ in 0..steps {
        let t = Instant::now();
        forward(&policy, &mut ws, &obs, 2, 1, &mut a).map_err(|e| anyhow::anyhow!("{e}"))?;
        fwd_ns.push(t.elapsed().as_nanos() as u64);
    }
    step_ns.sort_unstable();
    fwd_ns.sort_unstable();
    let m = macs(&policy);
    let fwd_p50 = quantile(&fwd_ns, 0.5);
    Ok(json!({
        "p50_ns": quantile(&step_ns, 0.5),
        "p99_ns": quantile(&step_ns, 0.99),
        "max_ns": step_ns.last().copied().unwrap_or(0),
        "macs": m,
        "forward_p50_ns": fwd_p50,
        "forward_p99_ns": quantile(&fwd_ns, 0.99),
        "forward_gmacs_per_s": m as f64 / fwd_p50.max(1) as f64,
        "commands": commands,
        "blob_bytes": blob.len(),
        "steps": steps,
    }))
}

fn bench_runtime(a: RuntimeBenchArgs) -> Result<()> {
    let pool = strider_sim::family::Pool::load_default()?;
    let robot = &pool.family.robots[0].1;
    let robots = pool.robot_names();
    let grounds = pool.file.pool_grounds.clone();
    let paper = crate::blobgen::random_blob(
        robot,
        &crate::blobgen::Shape::gnn_paper(),
        &robots,
        &grounds,
        1,
    )?;
    let compact = crate::blobgen::random_blob(
        robot,
        &crate::blobgen::Shape::gnn_compact(),
        &robots,
        &grounds,
        2,
    )?;
    let mlp =
        crate::blobgen::random_blob(robot, &crate::blobgen::Shape::mlp(), &robots, &grounds, 3)?;
    let out = json!({
        "paper": runtime_config(&paper, a.steps)?,
        "compact": runtime_config(&compact, a.steps)?,
        "mlp": runtime_config(&mlp, a.steps)?,
        "what": "one control step = 6 sensor messages in, one tick (observation, forward pass, clamp), 3 command messages out; host, 1 thread, release build",
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        for k in ["paper", "compact", "mlp"] {
            let c = &out[k];
            println!(
                "{k:<8} control step p50 {} ns, p99 {} ns, max {} ns; forward p50 {} ns; {} MACs ({:.2} GMAC/s)",
                c["p50_ns"], c["p99_ns"], c["max_ns"], c["forward_p50_ns"], c["macs"], c["forward_gmacs_per_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}

/// `C = A·B`, row-major `m × k` by `k × n`, by `matrixmultiply` itself: the comparator the
/// update is measured against, whatever the trainer's own products run on.
fn reference_sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    use crate::nn::Real;
    f32::matrixmultiply_gemm(m, k, n, 1.0, a, k, 1, b, n, 1, 0.0, c, n, 1);
}

/// The best of five trials of `f` (a peak is the best the machine does; one short trial
/// on a shared machine can land on a busy moment).
fn best_of_five(f: impl Fn() -> f64) -> f64 {
    (0..5).map(|_| f()).fold(0.0, f64::max)
}

/// sgemm GFLOP/s at `n × n × n` on `threads` threads (each thread its own product), best
/// of five trials.
fn sgemm_peak(n: usize, threads: usize) -> f64 {
    best_of_five(|| sgemm_peak_once(n, threads))
}

fn sgemm_peak_once(n: usize, threads: usize) -> f64 {
    let a = vec![0.5f32; n * n];
    let b = vec![0.25f32; n * n];
    let run = || {
        let mut c = vec![0.0f32; n * n];
        let t = Instant::now();
        let reps = 3;
        for _ in 0..reps {
            reference_sgemm(n, n, n, &a, &b, &mut c);
        }
        std::hint::black_box(&c);
        (2.0 * (n * n * n) as f64 * reps as f64) / t.elapsed().as_secs_f64() / 1e9
    };
    run(); // warm-up
    std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads).map(|_| s.spawn(run)).collect();
        hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
    })
}

/// sgemm GFLOP/s for `m × k × n` products on `threads` threads, many repetitions, best of
/// five trials.
fn sgemm_shape(m: usize, k: usize, n: usize, threads: usize) -> f64 {
    best_of_five(|| gemm_shape_once(false, m, k, n, threads))
}

/// The same for the trainer's own products (`<f32 as Real>::gemm`: `gemm.rs` where the CPU
/// has AVX-512F), the comparison the speed claim for them rests on.
fn trainer_gemm_shape(m: usize, k: usize, n: usize, threads: usize) -> f64 {
    best_of_five(|| gemm_shape_once(true, m, k, n, threads))
}

fn gemm_shape_once(trainer: bool, m: usize, k: usize, n: usize, threads: usize) -> f64 {
    use crate::nn::Real;
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let run = || {
        let mut c = vec![0.0f32; m * n];
        let reps = 1000;
        let t = Instant::now();
        for _ in 0..reps {
            if trainer {
                f32::gemm(m, k, n, 1.0, &a, k, 1, &b, n, 1, 0.0, &mut c, n, 1);
            } else {
                reference_sgemm(m, k, n, &a, &b, &mut c);
            }
        }
        std::hint::black_box(&c);
        (2.0 * (m * k * n) as f64 * reps as f64) / t.elapsed().as_secs_f64() / 1e9
    };
    run();
    std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads).map(|_| s.spawn(run)).collect();
        hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
    })
}

fn train_config(
    method: crate::train::Method,
    compact: bool,
    iterations: u64,
    threads: usize,
) -> Result<(serde_json::Value, Option<crate::ppo::PhaseTimes>)> {
    use crate::train::{setup, Method, TrainConfig};
    let mut cfg = TrainConfig {
        method,
        seed: 1,
        ..TrainConfig::default()
    };
    if method == Method::Mlp {
        cfg.tasks = vec!["hopper-00:concrete".into()];
    } else {
        cfg.ppo.num_envs = 20;
        cfg.ppo.num_steps = 102;
        if compact {
            cfg.net.hidden = 32;
            cfg.net.rounds = 2;
            cfg.net.head = vec![32];
        }
    }
    let per_iter = (cfg.ppo.num_envs * cfg.ppo.num_steps) as u64;
    cfg.steps = per_iter * (iterations + 1);
    let s = setup(&cfg)?;
    let macs = s.model.macs_per_sample();
    let tp = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("thread pool")?;
    tp.install(|| {
        let mut ppo = crate::train::fresh_learner(&s, &cfg);
        ppo.iterate(); // warm-up
                       // The two-thread update's phases, timed over the measured iterations.
        ppo.phase_times = (threads > 1).then(crate::ppo::PhaseTimes::default);
        let (mut roll, mut upd) = (0.0, 0.0);
        let t = Instant::now();
        for _ in 0..iterations {
            let m = ppo.iterate();
            roll += m.rollout_s;
            upd += m.update_s;
        }
        let wall = t.elapsed().as_secs_f64();
        let samples = (per_iter * iterations) as f64;
        // Update work: forward + backward ≈ 3 × the forward MACs, 2 FLOP each, per sample
        // per epoch.
        let flops = 6.0 * macs as f64 * samples * cfg.ppo.update_epochs as f64;
        let run = json!({
            "env_steps_per_s": samples / wall,
            "rollout_env_steps_per_s": samples / roll,
            "update_s_per_iteration": upd / iterations as f64,
            "update_gflops": flops / upd / 1e9,
            "macs_per_sample": macs,
            "samples_per_iteration": per_iter,
            "threads": threads,
        });
        Ok((run, ppo.phase_times))
    })
}

/// Per phase of the two-thread update ([`crate::ppo::PHASES`]), each side's mean µs per
/// minibatch over `runs`.
fn phases_json(runs: &[crate::ppo::PhaseTimes]) -> serde_json::Value {
    let count: usize = runs.iter().map(|t| t.minibatches).sum();
    let mut out = serde_json::Map::new();
    for (k, name) in crate::ppo::PHASES.iter().enumerate() {
        let per_side: Vec<f64> = (0..2)
            .map(|side| {
                let total: f64 = runs.iter().map(|t| t.seconds[side][k]).sum();
                1e6 * total / count.max(1) as f64
            })
            .collect();
        out.insert((*name).into(), json!(per_side));
    }
    serde_json::Value::Object(out)
}

fn bench_train(a: TrainBenchArgs) -> Result<()> {
    use crate::train::Method;
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    // The peak is measured before and after the configurations and the higher value kept:
    // this shared machine's speed drifts within a run, and the ratio should not flatter.
    let peak_1_before = sgemm_peak(512, 1);
    let peak_all_before = sgemm_peak(512, cores);
    // The update's own largest product: a GNN round on a minibatch chunk (rows = 32 samples ×
    // 4 nodes, k = 2H = 128, n = H = 64), as anchors.md's "at the model's shape".
    let model_shape = sgemm_shape(128, 128, 64, cores);
    let mut out = serde_json::Map::new();
    let mut measured = Vec::new();
    let mut peaks_all = Vec::new();
    // Each model's own largest product in its update, on a minibatch chunk of 32 samples
    // (`Ppo::minibatch`): the MLP's 64 × 64 hidden layer; a GNN round's update on 32 × 4
    // node rows, `[h ; mean] (2H) → H`.
    for (key, method, compact, shape) in [
        ("mlp", Method::Mlp, false, (32, 64, 64)),
        ("gnn_paper", Method::GnnEmbedding, false, (128, 128, 64)),
        ("gnn_compact", Method::GnnEmbedding, true, (128, 64, 32)),
    ] {
        if !a.only.is_empty() && !a.only.iter().any(|k| k == key) {
            continue;
        }
        // The paper-size GNN's is the shape measured above: reuse it.
        let own_shape = if shape == (128, 128, 64) {
            model_shape
        } else {
            sgemm_shape(shape.0, shape.1, shape.2, cores)
        };
        let trainer_shape = trainer_gemm_shape(shape.0, shape.1, shape.2, cores);
        let (mut ones, mut alls) = (Vec::new(), Vec::new());
        // Each all-threads run is bracketed by peak measurements: its ratio to the higher
        // of the two says how the update compares with the machine's speed of that moment
        // (this VM's two-thread speed drifts by up to 2× within minutes).
        let (mut adjacent, mut phases) = (Vec::new(), Vec::new());
        let mut before = sgemm_peak(512, cores);
        for _ in 0..a.repeats.max(1) {
            ones.push(train_config(method, compact, a.iterations, 1)?.0);
            let (run, times) = train_config(method, compact, a.iterations, cores)?;
            phases.extend(times);
            let after = sgemm_peak(512, cores);
            let peak = before.max(after);
            peaks_all.extend([before, after]);
            adjacent.push(run["update_gflops"].as_f64().unwrap_or(0.0) / peak);
            alls.push(run);
            before = after;
        }
        let runs_all: Vec<f64> = alls
            .iter()
            .filter_map(|r| r["env_steps_per_s"].as_f64())
            .map(f64::round)
            .collect();
        let runs_one: Vec<f64> = ones
            .iter()
            .filter_map(|r| r["env_steps_per_s"].as_f64())
            .map(f64::round)
            .collect();
        let (one, all) = (median_object(&ones), median_object(&alls));
        let mut v = all.clone();
        if let Some(o) = v.as_object_mut() {
            o.insert(
                "env_steps_per_s_1thread".into(),
                one["env_steps_per_s"].clone(),
            );
            o.insert("update_gflops_1thread".into(), one["update_gflops"].clone());
            o.insert(
                "scaling_all_vs_1thread".into(),
                json!(
                    all["env_steps_per_s"].as_f64().unwrap_or(0.0)
                        / one["env_steps_per_s"].as_f64().unwrap_or(1.0)
                ),
            );
            o.insert(
                "update_fraction_of_sgemm_at_model_shape".into(),
                json!(all["update_gflops"].as_f64().unwrap_or(0.0) / model_shape),
            );
            o.insert("sgemm_gflops_at_own_shape".into(), json!(own_shape));
            o.insert("sgemm_own_shape".into(), json!([shape.0, shape.1, shape.2]));
            o.insert(
                "update_fraction_of_sgemm_at_own_shape".into(),
                json!(all["update_gflops"].as_f64().unwrap_or(0.0) / own_shape),
            );
            o.insert(
                "update_fraction_of_adjacent_sgemm_peak".into(),
                json!(median(adjacent.clone())),
            );
            o.insert(
                "runs_update_fraction_of_adjacent_sgemm_peak".into(),
                json!(adjacent),
            );
            o.insert("runs_env_steps_per_s".into(), json!(runs_all));
            if !phases.is_empty() {
                o.insert(
                    "update_phases_us_per_minibatch".into(),
                    phases_json(&phases),
                );
            }
            o.insert("runs_env_steps_per_s_1thread".into(), json!(runs_one));
        }
        if let Some(o) = v.as_object_mut() {
            o.insert(
                "trainer_gemm_gflops_at_own_shape".into(),
                json!(trainer_shape),
            );
            o.insert(
                "trainer_gemm_vs_sgemm_at_own_shape".into(),
                json!(trainer_shape / own_shape),
            );
        }
        measured.push((key, v, one, own_shape, shape));
    }
    let peak_1 = peak_1_before.max(sgemm_peak(512, 1));
    let peak_all_after = sgemm_peak(512, cores);
    // The run's peak: the highest of every measurement in it (the strictest comparator).
    let peak_all = peaks_all
        .iter()
        .fold(peak_all_before.max(peak_all_after), |m, &p| m.max(p));
    for (key, mut v, one, own_shape, shape) in measured {
        let gflops = v["update_gflops"].as_f64().unwrap_or(0.0);
        if let Some(o) = v.as_object_mut() {
            o.insert(
                "update_fraction_of_sgemm_peak".into(),
                json!(gflops / peak_all),
            );
        }
        if !a.json {
            eprintln!(
                "{key:<12} {:>8.0} env-steps/s on {cores} threads ({:.0} on 1), update {:.1} GFLOP/s ({:.0} % of the run's sgemm peak, {:.0} % of the peak around each run; {:.0} % of sgemm at its own {}×{}×{}; there the trainer's gemm {:.1} GFLOP/s, {:.2}× sgemm's)",
                v["env_steps_per_s"].as_f64().unwrap_or(0.0),
                one["env_steps_per_s"].as_f64().unwrap_or(0.0),
                gflops,
                100.0 * gflops / peak_all,
                100.0 * v["update_fraction_of_adjacent_sgemm_peak"]
                    .as_f64()
                    .unwrap_or(0.0),
                100.0 * gflops / own_shape,
                shape.0,
                shape.1,
                shape.2,
                v["trainer_gemm_gflops_at_own_shape"].as_f64().unwrap_or(0.0),
                v["trainer_gemm_vs_sgemm_at_own_shape"].as_f64().unwrap_or(0.0),
            );
            if let Some(ph) = v["update_phases_us_per_minibatch"].as_object() {
                let parts: Vec<String> = ph
                    .iter()
                    .map(|(name, sides)| {
                        let at = |i: usize| sides[i].as_f64().unwrap_or(0.0);
                        format!("{name} {:.1}/{:.1}", at(0), at(1))
                    })
                    .collect();
                eprintln!(
                    "{:<12} µs per minibatch, side 0/1: {}",
                    "",
                    parts.join(", ")
                );
            }
        }
        out.insert(key.into(), v);
    }
    out.insert("sgemm_peak_gflops".into(), json!(peak_all));
    out.insert(
        "sgemm_peak_gflops_before_after".into(),
        json!([peak_all_before, peak_all_after]),
    );
    out.insert("sgemm_peak_gflops_1thread".into(), json!(peak_1));
    out.insert("sgemm_gflops_at_model_shape".into(), json!(model_shape));
    out.insert("threads".into(), json!(cores));
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::Value::Object(out))?
        );
    } else {
        println!("sgemm peak (512³, matrixmultiply, same run, the highest of its measurements): {peak_all:.1} GFLOP/s on {cores} threads ({peak_all_before:.1} before, {peak_all_after:.1} after), {peak_1:.1} on 1; at the update's shape (128×128×64): {model_shape:.1}");
    }
    Ok(())
}

/// Cycle budgets at 168 MHz: the paper-size policy inside the 8 ms period with 2× margin,
/// the compact one at 1 kHz.
const BUDGET_PAPER: u64 = 670_000;
const BUDGET_COMPACT: u64 = 168_000;

fn bench_firmware(a: FirmwareBenchArgs) -> Result<()> {
    use strider_sim::env::{Env, EnvConfig};
    use strider_sim::hil::HilConfig;
    let firmware = match a.firmware {
        Some(f) => f,
        None => crate::hil::default_firmware()?,
    };
    let pool = strider_sim::family::Pool::load_default()?;
    let task = pool
        .task("hopper-00:concrete")
        .map_err(anyhow::Error::msg)?;
    let robots = pool.robot_names();
    let grounds = pool.file.pool_grounds.clone();
    let dir = std::env::temp_dir().join(format!("strider-bench-fw-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let shapes = [
        (
            "gnn-paper",
            crate::blobgen::Shape::gnn_paper(),
            Some(BUDGET_PAPER),
        ),
        (
            "gnn-compact",
            crate::blobgen::Shape::gnn_compact(),
            Some(BUDGET_COMPACT),
        ),
        ("mlp", crate::blobgen::Shape::mlp(), None),
    ];
    let mut rows = Vec::new();
    for (name, shape, budget) in shapes {
        let blob = crate::blobgen::random_blob(&task.robot, &shape, &robots, &grounds, 1)?;
        let path = dir.join(format!("{name}.blob"));
        crate::util::write_atomic(&path, &blob)?;
        let policy =
            strider_runtime::blob::Policy::from_bytes(&blob).map_err(|e| anyhow::anyhow!("{e}"))?;
        let config = HilConfig {
            period_us: policy.manifest.control_period_us as u64,
            deadline_us: 100_000,
            episodes: a.episodes.max(1),
            seed: crate::eval::EVAL_SEED,
            robot_id: policy.robot_id(&task.robot.name).unwrap_or(0),
            ground_id: policy.ground_id(&task.ground.name).unwrap_or(0),
            faults: Default::default(),
            record_actions: false,
            startup_timeout_us: 10_000_000,
            ground_schedule: Vec::new(),
        };
        let mut env = Env::new(&task.robot, &task.ground, EnvConfig::default(), 1);
        let (report, fw) =
            crate::hil::run_qemu(&firmware, &path, &mut env, &config, None, |_, _| {})?;
        report.map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        let host = runtime_config(&blob, 2000)?;
        let insns = fw["instructions_per_step"]["p50"].as_u64().unwrap_or(0);
        let macs = fw["macs_per_step"].as_u64().unwrap_or(0);
        rows.push(json!({
            "config": name,
            "macs_per_step": macs,
            "instructions_per_step_p50": insns,
            "instructions_per_step_max": fw["instructions_per_step"]["max"],
            "instructions_per_mac": insns as f64 / macs.max(1) as f64,
            "cycle_budget_168mhz": budget,
            "instructions_within_budget": budget.map(|b| insns <= b),
            "budget_used": budget.map(|b| insns as f64 / b as f64),
            "blob_flash_bytes": fw["blob_flash_bytes"],
            "firmware_flash_bytes": fw["firmware_flash_bytes"],
            "static_ram_bytes": fw["static_ram_bytes"],
            "stack_high_water_bytes": fw["stack_high_water_bytes"],
            "policy_ticks_measured": fw["policy_ticks"],
            "host_forward_p50_ns": host["forward_p50_ns"],
            "host_step_p50_ns": host["p50_ns"],
        }));
    }
    let _ = std::fs::remove_dir_all(&dir);
    let out = json!({
        "method": "qemu-system-arm -machine mps2-an386 -icount shift=0: SysTick-timed ticks, calibrated by a loop of known instruction count; instructions, not cycles (QEMU does not model the M4 pipeline)",
        "configs": rows,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("firmware on Cortex-M4F (QEMU mps2-an386, -icount; instructions, not cycles):");
    println!(
        "{:<12} {:>8} {:>12} {:>9} {:>16} {:>9} {:>9} {:>9} {:>10}",
        "config",
        "MACs",
        "insns/step",
        "insns/MAC",
        "budget@168MHz",
        "blob B",
        "RAM B",
        "stack B",
        "host fwd"
    );
    for r in out["configs"].as_array().into_iter().flatten() {
        let n = |k: &str| r[k].as_u64().unwrap_or(0);
        let budget = match r["cycle_budget_168mhz"].as_u64() {
            Some(b) => format!(
                "{b} ({:.0}%)",
                100.0 * r["budget_used"].as_f64().unwrap_or(0.0)
            ),
            None => "-".into(),
        };
        println!(
            "{:<12} {:>8} {:>12} {:>9.2} {:>16} {:>9} {:>9} {:>9} {:>8}ns",
            r["config"].as_str().unwrap_or(""),
            n("macs_per_step"),
            n("instructions_per_step_p50"),
            r["instructions_per_mac"].as_f64().unwrap_or(f64::NAN),
            budget,
            n("blob_flash_bytes"),
            n("static_ram_bytes"),
            n("stack_high_water_bytes"),
            n("host_forward_p50_ns"),
        );
    }
    Ok(())
}
