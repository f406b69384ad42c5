//! `strider bench train`: the trainer's env-steps per second and the update's GFLOP/s against the machine's sgemm peak, same run.

use super::median;
use super::median_object;
use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;
use std::time::Instant;
use strider::ppo::UpdatePath;

/// Options of `bench train`.
#[derive(Args)]
pub struct TrainBenchArgs {
    /// Measured PPO iterations per configuration (after one warm-up iteration).
    #[arg(long, value_parser = crate::cmd::positive::<u64>, default_value_t = 3)]
    iterations: u64,
    /// Alternating repetitions (1 thread, all threads); medians are reported (a machine's
    /// speed can drift between runs).
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 3)]
    repeats: usize,
    /// Measure only these configurations (`mlp`, `gnn-paper`, `gnn-compact`, `recipe`;
    /// repeatable); all four by default. Their JSON keys are `mlp`, `gnn_paper`,
    /// `gnn_compact`, `recipe` (accepted here too). `recipe` is `strider train`'s default
    /// configuration on the training tasks. The first one measured is measured again
    /// beside a CPU-bound thread the bench starts (`loaded`).
    #[arg(long = "only", value_parser = ["mlp", "gnn-paper", "gnn-compact", "gnn_paper", "gnn_compact", "recipe"])]
    only: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `C = A·B`, row-major `m × k` by `k × n`, by `matrixmultiply` itself: the comparator the
/// update is measured against, whatever the trainer's own products run on.
fn reference_sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    use strider::kernels::Real;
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
    use strider::kernels::Real;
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

/// The configurations measured, by JSON key: CleanRL's MLP on one task, the paper-size and
/// the compact GNN-embedding on the paper's batch shape, and `strider train`'s default.
fn bench_config(key: &str) -> strider::train::TrainConfig {
    use strider::train::{Method, TrainConfig};
    let mut cfg = TrainConfig {
        seed: 1,
        ..TrainConfig::default()
    };
    if key == "recipe" {
        return cfg;
    }
    cfg.method = if key == "mlp" {
        Method::Mlp
    } else {
        Method::GnnEmbedding
    };
    cfg.ppo = strider::ppo::PpoConfig::cleanrl();
    cfg.net = strider::train::NetConfig::paper();
    if key == "mlp" {
        cfg.tasks = vec!["hopper-00:concrete".into()];
    } else {
        cfg.ppo.num_envs = 20;
        cfg.ppo.num_steps = 102;
        if key == "gnn_compact" {
            cfg.net.hidden = 32;
            cfg.net.rounds = 2;
            cfg.net.head = vec![32];
        }
    }
    cfg
}

/// `iterations` measured PPO iterations of `cfg` (after a warm-up one) on `threads`
/// threads, the update taking `path`.
fn train_config(
    cfg: &strider::train::TrainConfig,
    iterations: u64,
    threads: usize,
    path: strider::ppo::UpdatePath,
) -> Result<(serde_json::Value, Option<strider::ppo::PhaseTimes>)> {
    use strider::train::setup;
    let mut cfg = cfg.clone();
    let per_iter = (cfg.ppo.num_envs * cfg.ppo.num_steps) as u64;
    cfg.steps = per_iter * (iterations + 1);
    let s = setup(&cfg)?;
    let macs = s.model().macs_per_sample();
    let tp = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("thread pool")?;
    tp.install(|| {
        let mut ppo = strider::train::fresh_learner(&s, &cfg)?;
        ppo.update_path = path;
        ppo.iterate(); // warm-up
                       // The two-thread update's phases, timed over the measured iterations.
        ppo.phase_times = (threads > 1).then(strider::ppo::PhaseTimes::default);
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

/// Per phase of the two-thread update ([`strider::ppo::PHASES`]), each side's mean µs per
/// minibatch over `runs`.
fn phases_json(runs: &[strider::ppo::PhaseTimes]) -> serde_json::Value {
    let count: usize = runs.iter().map(|t| t.minibatches).sum();
    let mut out = serde_json::Map::new();
    for (k, name) in strider::ppo::PHASES.iter().enumerate() {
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

pub(super) fn bench_train(a: TrainBenchArgs) -> Result<()> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    // The peak is measured before and after the configurations and the higher value kept:
    // a shared machine's speed can drift within a run, and the ratio must not flatter.
    let peak_1_before = sgemm_peak(512, 1);
    let peak_all_before = sgemm_peak(512, cores);
    // The update's own largest product: a GNN round on a minibatch chunk (rows = 32 samples ×
    // 4 nodes, k = 2H = 128, n = H = 64).
    let model_shape = sgemm_shape(128, 128, 64, cores);
    let mut out = serde_json::Map::new();
    let mut measured = Vec::new();
    let mut peaks_all = Vec::new();
    // Each model's own largest product in its update, on a minibatch chunk of 32 samples
    // (`Ppo::minibatches`): the MLP's 64 × 64 hidden layer; a GNN round's update on 32 × 4
    // node rows, `[h ; mean] (2H) → H`.
    // The recipe's: a GNN round on one chunk (half a minibatch) of its node rows.
    let recipe = bench_config("recipe");
    let p = &recipe.ppo;
    let minibatch = p.num_envs * p.num_steps / p.num_minibatches.max(1);
    let recipe_shape = (
        minibatch.div_ceil(2).max(32) * 4,
        2 * recipe.net.hidden,
        recipe.net.hidden,
    );
    for (key, shape) in [
        ("mlp", (32, 64, 64)),
        ("gnn_paper", (128, 128, 64)),
        ("gnn_compact", (128, 64, 32)),
        ("recipe", recipe_shape),
    ] {
        if !a.only.is_empty() && !a.only.iter().any(|k| k.replace('-', "_") == key) {
            continue;
        }
        let cfg = bench_config(key);
        let (v, one, own_shape) =
            measure_config(&a, (&cfg, shape), model_shape, cores, &mut peaks_all)?;
        measured.push((key, v, one, own_shape, shape));
    }
    let loaded = match measured.first() {
        Some((key, ..)) if cores > 1 => Some(loaded_row(&a, key, cores)?),
        _ => None,
    };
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
            print_config(key, &v, &one, (own_shape, shape), peak_all, cores);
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
    if let Some(l) = loaded {
        if !a.json {
            print_loaded(&l);
        }
        out.insert("loaded".into(), l);
    }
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

/// One model's runs (`repeats` alternating 1-thread and all-threads runs, each
/// all-threads run bracketed by sgemm peaks, pushed to `peaks_all`): the all-threads
/// medians with the ratios, the 1-thread medians, and sgemm's GFLOP/s at the model's own
/// largest product.
fn measure_config(
    a: &TrainBenchArgs,
    (cfg, shape): (&strider::train::TrainConfig, (usize, usize, usize)),
    model_shape: f64,
    cores: usize,
    peaks_all: &mut Vec<f64>,
) -> Result<(serde_json::Value, serde_json::Value, f64)> {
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
    // (a shared machine's two-thread speed can drift by 2× within minutes).
    let (mut adjacent, mut phases) = (Vec::new(), Vec::new());
    let mut before = sgemm_peak(512, cores);
    for _ in 0..a.repeats.max(1) {
        ones.push(train_config(cfg, a.iterations, 1, UpdatePath::Auto)?.0);
        let (run, times) = train_config(cfg, a.iterations, cores, UpdatePath::TwoThreads)?;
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
    Ok((v, one, own_shape))
}

/// Configuration `key` beside one CPU-bound thread of this process (a shared machine):
/// env-steps/s on one thread, on every core with the lockstep update, and on every core
/// with the default path choice; medians over `repeats`.
fn loaded_row(a: &TrainBenchArgs, key: &str, cores: usize) -> Result<serde_json::Value> {
    let cfg = bench_config(key);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let runs = std::thread::scope(|s| -> Result<[Vec<f64>; 3]> {
        s.spawn(|| {
            let mut x = 1.0f64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                for _ in 0..10_000 {
                    x = std::hint::black_box(x * 1.000_000_1 + 1e-9);
                }
            }
        });
        let mut runs: [Vec<f64>; 3] = Default::default();
        let result = (|| {
            for _ in 0..a.repeats.max(1) {
                for (k, (threads, path)) in [
                    (1, UpdatePath::Auto),
                    (cores, UpdatePath::TwoThreads),
                    (cores, UpdatePath::Auto),
                ]
                .into_iter()
                .enumerate()
                {
                    let v = train_config(&cfg, a.iterations, threads, path)?.0;
                    runs[k].push(v["env_steps_per_s"].as_f64().unwrap_or(0.0).round());
                }
            }
            Ok(())
        })();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        result.map(|()| runs)
    })?;
    let [one, lockstep, auto] = runs.map(|r| (median(r.clone()), r));
    Ok(json!({
        "config": key,
        "background": "one CPU-bound thread",
        "env_steps_per_s_1thread": one.0,
        "env_steps_per_s_lockstep": lockstep.0,
        "env_steps_per_s": auto.0,
        "all_vs_1thread": auto.0 / one.0.max(1e-9),
        "lockstep_vs_1thread": lockstep.0 / one.0.max(1e-9),
        "threads": cores,
        "runs_env_steps_per_s_1thread": one.1,
        "runs_env_steps_per_s_lockstep": lockstep.1,
        "runs_env_steps_per_s": auto.1,
    }))
}

fn print_loaded(l: &serde_json::Value) {
    eprintln!(
        "loaded ({}, beside {}): {:.0} env-steps/s on {} threads with the measured path choice, {:.0} with the lockstep always, {:.0} on 1 thread ({:.2}× and {:.2}× the 1-thread speed)",
        l["config"].as_str().unwrap_or(""),
        l["background"].as_str().unwrap_or(""),
        l["env_steps_per_s"].as_f64().unwrap_or(0.0),
        l["threads"],
        l["env_steps_per_s_lockstep"].as_f64().unwrap_or(0.0),
        l["env_steps_per_s_1thread"].as_f64().unwrap_or(0.0),
        l["all_vs_1thread"].as_f64().unwrap_or(0.0),
        l["lockstep_vs_1thread"].as_f64().unwrap_or(0.0),
    );
}

/// One model's human-readable line (and its update's phases).
fn print_config(
    key: &str,
    v: &serde_json::Value,
    one: &serde_json::Value,
    (own_shape, shape): (f64, (usize, usize, usize)),
    peak_all: f64,
    cores: usize,
) {
    let gflops = v["update_gflops"].as_f64().unwrap_or(0.0);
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
