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

/// Cycle budgets at 168 MHz: the paper-size policy inside the 8 ms period with 2× margin,
/// the compact one at 1 kHz.
const BUDGET_PAPER: u64 = 670_000;

const BUDGET_COMPACT: u64 = 168_000;

pub(super) fn bench_firmware(a: FirmwareBenchArgs) -> Result<()> {
    use strider_sim::env::{Env, EnvConfig};
    use strider_sim::hil::HilConfig;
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
        ("mlp", strider::blob_writer::Shape::mlp(), None),
    ];
    let mut rows = Vec::new();
    for (name, shape, budget) in shapes {
        let blob = strider::blob_writer::random_blob(&task.robot, &shape, &robots, &grounds, 1)?;
        let path = dir.join(format!("{name}.blob"));
        strider::files::write_atomic(&path, &blob)?;
        let policy =
            strider_runtime::blob::Policy::from_bytes(&blob).map_err(|e| anyhow::anyhow!("{e}"))?;
        let config = HilConfig {
            period_us: policy.manifest.control_period_us as u64,
            deadline_us: 100_000,
            episodes: a.episodes.max(1),
            seed: strider::eval::EVAL_SEED,
            robot_id: policy.robot_id(&task.robot.name).unwrap_or(0),
            ground_id: policy.ground_id(&task.ground.name).unwrap_or(0),
            faults: Default::default(),
            record_actions: false,
            startup_timeout_us: 10_000_000,
            ground_schedule: Vec::new(),
        };
        let mut env = Env::new(&task.robot, &task.ground, EnvConfig::of(&task.robot), 1);
        let (report, fw) =
            strider::hil::run_qemu(&firmware, &path, &mut env, &config, None, |_, _| {})?;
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
