//! `strider demo`: the newcomer's tour, end to end on a small pool. It trains the compact
//! GNN-embedding on four robot × ground combinations (each of four robots on one of two
//! grounds), exports the blob, runs it in-process hardware-in-the-loop on a seen and an
//! unseen combination (a seen robot on a seen ground, never paired in training), evaluates
//! every seen and unseen combination, and writes a rendered rollout and the learning curve.
//!
//! The run directory is an ordinary training run: running the demo again reuses (or
//! finishes) the training and redoes the rest.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;
use strider::eval::{evaluate, EVAL_SEED};
use strider::ppo::PpoConfig;
use strider::tasks::load_pool;
use strider::train::{train, Method, NetConfig, TrainConfig};
use strider_runtime::controller::TickMode;
use strider_sim::env::{Env, EnvConfig};

/// The demo's training combinations: robot `i` on concrete (even `i`) or grass (odd).
pub const SEEN: [&str; 4] = [
    "hopper-00:concrete",
    "hopper-01:grass",
    "hopper-02:concrete",
    "hopper-03:grass",
];
/// The held-out combinations: the same robots on the other ground.
pub const UNSEEN: [&str; 4] = [
    "hopper-00:grass",
    "hopper-01:concrete",
    "hopper-02:grass",
    "hopper-03:concrete",
];

/// Options of `demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Run directory (training run, blob, rollout, curve).
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Training budget in env steps.
    #[arg(long, value_parser = crate::cmd::positive::<u64>, default_value_t = 3_000_000)]
    steps: u64,
    /// Training seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// The demo's training configuration.
pub fn demo_config(steps: u64, seed: u64, pool: Option<PathBuf>) -> TrainConfig {
    TrainConfig {
        method: Method::GnnEmbedding,
        steps,
        seed,
        tasks: vec![SEEN.join(",")],
        pool,
        net: NetConfig {
            hidden: 32,
            rounds: 2,
            head: vec![32],
            ..NetConfig::default()
        },
        // Two worlds per task, 2,048 samples per iteration.
        ppo: PpoConfig {
            num_envs: 8,
            num_steps: 256,
            ..PpoConfig::cleanrl()
        },
        ..TrainConfig::default()
    }
}

/// Runs the demo.
pub fn run(a: DemoArgs) -> Result<()> {
    let started = Instant::now();
    let pool = load_pool(a.pool.as_deref())?;
    let cfg = demo_config(a.steps, a.seed, a.pool.clone());
    println!(
        "strider demo: one compact GNN-embedding policy (H 32, T 2) for 4 robots × 2 grounds, \
         trained by PPO on {} and tested on {} too\n",
        SEEN.join(", "),
        UNSEEN.join(", ")
    );
    // 1. Train (or reuse a finished run in the same directory).
    let resume = a.out.join("checkpoint.json").exists();
    if resume {
        let stored = TrainConfig::load(&a.out.join("config.toml"))?;
        if stored != cfg {
            bail!(
                "{} holds another training run; pass another --out (nothing was changed)",
                a.out.display()
            );
        }
    }
    println!(
        "1. training {} env steps into {} …",
        a.steps,
        a.out.display()
    );
    let t = Instant::now();
    train(cfg, &a.out, resume, None, a.quiet)?;
    let train_s = t.elapsed().as_secs_f64();

    // 2. The exported blob.
    let blob_path = a.out.join("policy.blob");
    let bytes = strider::files::read_blob(&blob_path)?;
    let policy = strider::files::policy_of(&blob_path, &bytes)?;
    println!(
        "2. exported {} ({} bytes, {} multiply-accumulates per control step)",
        blob_path.display(),
        bytes.len(),
        strider_runtime::model::macs(&policy)
    );

    // 3. Hardware in the loop, in process: the simulator as the robot on the bus.
    println!("3. hardware in the loop (in process, the bus protocol, 125 Hz virtual time):");
    let mut hil_rows = Vec::new();
    for (kind, name) in [("seen", SEEN[0]), ("unseen", UNSEEN[0])] {
        let task = pool.task(name).map_err(anyhow::Error::msg)?;
        let config = strider::hil::hil_config(&policy, &task, 1, EVAL_SEED)?;
        let mut env = Env::new(
            &task.robot,
            &task.ground,
            EnvConfig::of(&task.robot),
            EVAL_SEED,
        );
        let (report, extra) = strider::hil::run_inproc(
            policy.clone(),
            TickMode::SensorSet.into(),
            &mut env,
            &config,
            None,
            |_, _| {},
        );
        let report = report.map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        let e = report.episodes.first().context("no episode")?;
        println!(
            "   {name:<20} {kind:<7} return {:>7.1}  length {:>4}  {:<10} frames {}/{}  deadline misses {}  tick p50 {:.1} µs",
            e.ret,
            e.length,
            e.end,
            report.frames_sent,
            report.frames_received,
            report.deadline_misses,
            extra["step_ns"]["p50"].as_f64().unwrap_or(f64::NAN) / 1000.0
        );
        hil_rows.push((name, e.ret));
    }

    // 4. Every combination, 3 episodes each, with the runtime's forward pass.
    let seen = SEEN
        .iter()
        .map(|n| pool.task(n).map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    let unseen = UNSEEN
        .iter()
        .map(|n| pool.task(n).map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    let es = evaluate(&policy, &seen, 3, EVAL_SEED)?;
    let eu = evaluate(&policy, &unseen, 3, EVAL_SEED)?;
    println!("4. evaluation, 3 episodes per combination:");
    println!(
        "   {:<20} {:>8} {:>8}     {:<20} {:>8} {:>8}",
        "seen", "return", "length", "unseen", "return", "length"
    );
    for (s, u) in es.iter().zip(&eu) {
        println!(
            "   {:<20} {:>8.1} {:>8.1}     {:<20} {:>8.1} {:>8.1}",
            s.task, s.mean_return, s.mean_length, u.task, u.mean_return, u.mean_length
        );
    }
    let mean = |v: &[strider::eval::TaskEval]| {
        v.iter().map(|e| e.mean_return).sum::<f64>() / v.len().max(1) as f64
    };
    let (ms, mu) = (mean(&es), mean(&eu));
    println!(
        "   {:<20} {:>8.1} {:>8}     {:<20} {:>8.1}",
        "mean", ms, "", "mean", mu
    );

    // 5. A rendered rollout and the learning curve.
    let gif = a.out.join("rollout.gif");
    let r = strider::render::render(&policy, &seen[0], EVAL_SEED, 1000, &gif)?;
    println!(
        "5. wrote {} ({} frames, return {:.1}) and {}",
        gif.display(),
        r.frames,
        r.ret,
        a.out.join("curves.png").display()
    );
    println!(
        "\n{} — mean return {ms:.1} on the seen combinations, {mu:.1} on the unseen ones; training {train_s:.0} s, demo {:.0} s.",
        if ms >= 1000.0 { "The hopper hops forward" } else { "Not hopping well yet (train longer with --steps)" },
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
