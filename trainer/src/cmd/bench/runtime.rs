//! `strider bench runtime`: the runtime's forward pass and controller tick on the host.

use super::quantile;
use anyhow::Result;
use clap::Args;
use serde_json::json;
use std::time::Instant;

/// Options of `bench runtime`.
#[derive(Args)]
pub struct RuntimeBenchArgs {
    /// Control steps measured per configuration.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 20_000)]
    steps: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// One configuration: per-step latency of the full controller step and of the forward pass
/// alone.
pub(super) fn runtime_config(blob: &[u8], steps: usize) -> Result<serde_json::Value> {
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

pub(super) fn bench_runtime(a: RuntimeBenchArgs) -> Result<()> {
    let pool = strider_sim::family::Pool::load_default()?;
    let robot = &pool.family.robots[0].1;
    let robots = pool.robot_names();
    let grounds = pool.file.pool_grounds.clone();
    let paper = strider::blob_writer::random_blob(
        robot,
        &strider::blob_writer::Shape::gnn_paper(),
        &robots,
        &grounds,
        1,
    )?;
    let compact = strider::blob_writer::random_blob(
        robot,
        &strider::blob_writer::Shape::gnn_compact(),
        &robots,
        &grounds,
        2,
    )?;
    let mlp = strider::blob_writer::random_blob(
        robot,
        &strider::blob_writer::Shape::mlp(),
        &robots,
        &grounds,
        3,
    )?;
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
