//! `strider bench …`: speed measured against a comparator in the same run, one file per subject.

mod firmware;
mod runtime;
mod sim;
mod train;

use firmware::{bench_firmware, FirmwareBenchArgs};
use runtime::{bench_runtime, RuntimeBenchArgs};
use sim::{bench_sim, SimBenchArgs};
use train::{bench_train, TrainBenchArgs};

use anyhow::Result;
use clap::Subcommand;
use serde_json::json;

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

/// Runs a bench subcommand.
pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Sim(a) => bench_sim(a),
        BenchCommand::Runtime(a) => bench_runtime(a),
        BenchCommand::Train(a) => bench_train(a),
        BenchCommand::Firmware(a) => bench_firmware(a),
    }
}

pub(super) fn median(mut v: Vec<f64>) -> f64 {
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

/// The per-field median of JSON objects with numeric fields.
pub(super) fn median_object(runs: &[serde_json::Value]) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    if let Some(first) = runs.first().and_then(|v| v.as_object()) {
        for k in first.keys() {
            let vals: Vec<f64> = runs.iter().filter_map(|r| r[k].as_f64()).collect();
            out.insert(k.clone(), json!(median(vals)));
        }
    }
    serde_json::Value::Object(out)
}

pub(super) fn quantile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
