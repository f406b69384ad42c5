//! `strider bench firmware`: instructions per control step and per MAC, flash and RAM, on the firmware under QEMU.

use super::runtime::runtime_config;
use anyhow::Result;
use clap::Args;
use serde_json::json;

/// Options of `bench firmware`.
#[derive(Args)]
pub struct FirmwareBenchArgs {
    /// The firmware ELF (default: this source tree's, built first if needed; it honours
    /// CARGO_TARGET_DIR).
    #[arg(long)]
    firmware: Option<std::path::PathBuf>,
    /// HIL episodes per configuration (the policies are random, so episodes are short).
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 3)]
    episodes: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Cycle budgets at 168 MHz: the paper-size policy and the default network (its 128 × 128
/// head) inside the 8 ms period with 2× margin, the compact ones (and the default network
/// with a 64 × 64 head) at 1 kHz.
const BUDGET_PAPER: u64 = 670_000;

const BUDGET_COMPACT: u64 = 168_000;

/// One configuration: a blob (written to a file for QEMU) on a task.
struct Run<'a> {
    name: &'a str,
    blob: &'a [u8],
    task: &'a strider_sim::family::Task,
    budget: Option<u64>,
}

/// HIL episodes of `run` against the firmware; its row of the table.
fn measure(
    firmware: &std::path::Path,
    dir: &std::path::Path,
    run: &Run<'_>,
    episodes: usize,
) -> Result<serde_json::Value> {
    use strider_sim::env::{Env, EnvConfig};
    let path = dir.join(format!("{}.blob", run.name.replace(':', "-")));
    strider::files::write_atomic(&path, run.blob)?;
    let policy =
        strider_runtime::blob::Policy::from_bytes(run.blob).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (robot, ground) = strider::tasks::task_ids(&policy, run.task)?;
    let mut config = strider::hil::hil_config_ids(
        &policy,
        robot,
        ground,
        episodes.max(1),
        strider::eval::EVAL_SEED,
    );
    config.deadline_us = 100_000;
    let mut rules = EnvConfig::of(&run.task.robot);
    rules.max_episode_steps = MAX_STEPS;
    let mut env = Env::new(&run.task.robot, &run.task.ground, rules, 1);
    let (report, fw) = strider::hil::run_qemu(firmware, &path, &mut env, &config, None, |_, _| {})?;
    report.map_err(|e| anyhow::anyhow!("{}: {e}", run.name))?;
    // The host's runtime bench drives a Hopper: measured for blobs of one graph only.
    let host = if policy.manifest.graph_count() == 1 {
        runtime_config(run.blob, 2000)?
    } else {
        json!({})
    };
    let insns = fw["instructions_per_step"]["p50"].as_u64().unwrap_or(0);
    // The MACs of this task's robot's graph (the firmware reports the largest graph's).
    let graph = policy.manifest.graph_of_robot(robot).map_or(0, |g| g.index);
    let macs = strider_runtime::model::macs_of_graph(&policy, graph) as u64;
    let budget = run.budget;
    Ok(json!({
        "config": run.name,
        "task": run.task.name,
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
    }))
}

/// The network `strider train` builds with its defaults and the GNN head `head`, as its
/// blobs record it.
fn recipe_shape(head: &[usize]) -> Result<strider::blob_writer::Shape> {
    let mut cfg = strider::train::TrainConfig::default();
    cfg.net.head = head.to_vec();
    let setup = strider::train::setup(&cfg)?;
    Ok(setup.model().spec.shape())
}

/// Episodes end after this many control steps: enough steps to measure, and a random
/// HalfCheetah (which never falls) at 20 Hz would otherwise take 50 s per episode.
const MAX_STEPS: usize = 200;

pub(super) fn bench_firmware(a: FirmwareBenchArgs) -> Result<()> {
    let firmware = match a.firmware {
        Some(f) => f,
        None => strider::hil::default_firmware()?,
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
            strider::blob_writer::Shape::gnn_paper(),
            Some(BUDGET_PAPER),
        ),
        (
            "gnn-compact",
            strider::blob_writer::Shape::gnn_compact(),
            Some(BUDGET_COMPACT),
        ),
        (
            "gnn-recipe",
            recipe_shape(&strider::train::NetConfig::default().head)?,
            Some(BUDGET_PAPER),
        ),
        (
            "gnn-recipe-64",
            recipe_shape(&[64, 64])?,
            Some(BUDGET_COMPACT),
        ),
        ("mlp", strider::blob_writer::Shape::mlp(), None),
    ];
    let mut rows = Vec::new();
    for (name, shape, budget) in shapes {
        let blob = strider::blob_writer::random_blob(&task.robot, &shape, &robots, &grounds, 1)?;
        let run = Run {
            name,
            blob: &blob,
            task: &task,
            budget,
        };
        rows.push(measure(&firmware, &dir, &run, a.episodes)?);
    }
    // One compact GNN over the mixed pool's three skeletons, on each of them.
    let mixed_pool =
        strider_sim::family::Pool::load(&strider_sim::data::data_dir().join("mixed-pool.toml"))?;
    let all: Vec<_> = mixed_pool
        .family
        .robots
        .iter()
        .map(|(_, r)| (r.name.clone(), r.clone()))
        .collect();
    let shape = strider::blob_writer::Shape::gnn_compact();
    let blob = strider::blob_writer::random_mixed_blob(&all, &shape, &grounds, 1)?;
    for skeleton in ["hopper", "walker2d", "half-cheetah"] {
        let task = mixed_pool
            .task(&format!("{skeleton}-00:concrete"))
            .map_err(anyhow::Error::msg)?;
        let name = format!("gnn-compact-mixed:{skeleton}");
        let run = Run {
            name: &name,
            blob: &blob,
            task: &task,
            budget: Some(BUDGET_COMPACT),
        };
        rows.push(measure(&firmware, &dir, &run, a.episodes)?);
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
        "{:<30} {:>8} {:>12} {:>9} {:>16} {:>9} {:>9} {:>9} {:>10}",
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
        let host = r["host_forward_p50_ns"]
            .as_u64()
            .map_or("-".into(), |ns| format!("{ns}ns"));
        println!(
            "{:<30} {:>8} {:>12} {:>9.2} {:>16} {:>9} {:>9} {:>9} {:>10}",
            r["config"].as_str().unwrap_or(""),
            n("macs_per_step"),
            n("instructions_per_step_p50"),
            r["instructions_per_mac"].as_f64().unwrap_or(f64::NAN),
            budget,
            n("blob_flash_bytes"),
            n("static_ram_bytes"),
            n("stack_high_water_bytes"),
            host,
        );
    }
    Ok(())
}
