//! Hardware-in-the-loop runs of a policy blob: the runtime's controller against the
//! simulator's robot stand-in (`strider_sim::hil`) in this process on virtual time, or the
//! firmware under QEMU ([`qemu`]) over its emulated UART.
//!
//! This lives in the trainer's library rather than in `strider-sim` because it joins what
//! the simulator does not need: the runtime's controller, child processes (QEMU) and the
//! firmware image. The robot's side of the bus stays in `strider_sim::hil`.

pub mod can;
pub mod qemu;

use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use strider_runtime::blob::Policy;
use strider_runtime::controller::{self, Controller, ControllerConfig, TickMode};
use strider_sim::env::Env;
use strider_sim::hil::capture::Capture;
use strider_sim::hil::faults::FaultConfig;
use strider_sim::hil::transport::{Inproc, Tcp};
use strider_sim::hil::{percentiles, HilConfig, HilError, HilReport};

/// The controller's counters as JSON (the `controller` key of `hil --json`).
pub fn counters_json(c: &strider_runtime::controller::Counters) -> serde_json::Value {
    c.named()
        .iter()
        .map(|&(name, value)| (name.to_owned(), json!(value)))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// How the controller rides out a lossy link: the [`ControllerConfig`] fields of the same
/// names, as the `controller`, `hil` and `experiment robustness` flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::Args)]
pub struct LossTolerance {
    /// Periods a missing reading is held past the sensor timeout (state Degraded) before the
    /// robot is stopped.
    #[arg(long, default_value_t = controller::DEFAULT_HOLD_PERIODS)]
    pub hold_periods: u32,
    /// Extrapolate a held joint angle, torso height and pitch by their last rates to the
    /// time of the rest of the sensor set (`true` or `false`).
    #[arg(long, default_value_t = controller::DEFAULT_EXTRAPOLATE_HELD, action = clap::ArgAction::Set)]
    pub extrapolate_held: bool,
    /// Copies of each command frame per tick (1 to 3): a second copy turns a link's loss
    /// rate p into p² for commands, at one more frame per joint per period.
    #[arg(long, default_value_t = controller::DEFAULT_COMMAND_REPEAT,
          value_parser = clap::value_parser!(u8).range(1..=controller::MAX_COMMAND_REPEAT as i64))]
    pub command_repeat: u8,
}

impl Default for LossTolerance {
    fn default() -> Self {
        LossTolerance {
            hold_periods: controller::DEFAULT_HOLD_PERIODS,
            extrapolate_held: controller::DEFAULT_EXTRAPOLATE_HELD,
            command_repeat: controller::DEFAULT_COMMAND_REPEAT,
        }
    }
}

impl LossTolerance {
    /// Sets these fields of `cfg`.
    pub fn apply(&self, cfg: &mut ControllerConfig) {
        cfg.hold_periods = self.hold_periods;
        cfg.extrapolate_held = self.extrapolate_held;
        cfg.command_repeat = self.command_repeat;
    }

    /// The same settings as `strider controller` flags.
    pub fn flags(&self) -> [String; 6] {
        [
            "--hold-periods".into(),
            self.hold_periods.to_string(),
            "--extrapolate-held".into(),
            self.extrapolate_held.to_string(),
            "--command-repeat".into(),
            self.command_repeat.to_string(),
        ]
    }
}

/// What an in-process controller is set to beyond the blob's defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ControllerSetup {
    /// When it ticks.
    pub tick: TickMode,
    /// How it rides out lost frames.
    pub tolerance: LossTolerance,
    /// [`ControllerConfig::ground_blend_cycles`].
    pub ground_blend_cycles: u16,
}

impl From<TickMode> for ControllerSetup {
    fn from(tick: TickMode) -> Self {
        ControllerSetup {
            tick,
            tolerance: LossTolerance::default(),
            ground_blend_cycles: controller::DEFAULT_GROUND_BLEND_CYCLES,
        }
    }
}

/// Runs `config.episodes` episodes against the runtime's controller in this process, on
/// virtual time; returns the robot's report and the controller's counters and tick times.
pub fn run_inproc(
    policy: Policy<'_>,
    setup: ControllerSetup,
    env: &mut Env,
    config: &HilConfig,
    capture: Option<&mut Capture>,
    progress: impl FnMut(usize, &strider_sim::hil::EpisodeReport),
) -> (Result<HilReport, HilError>, serde_json::Value) {
    let mut cc = ControllerConfig::for_period(config.period_us as u32);
    cc.tick = setup.tick;
    cc.ground_blend_cycles = setup.ground_blend_cycles;
    setup.tolerance.apply(&mut cc);
    let mut t = Inproc::new(Controller::new(policy, cc, 0));
    let r = strider_sim::hil::run(env, &mut t, config, capture, progress);
    let c = t.counters();
    let (p50, p99, max) = percentiles(t.tick_ns());
    (
        r,
        json!({
            "controller": counters_json(&c),
            "step_ns": {"p50": p50, "p99": p99, "max": max, "clock": "host wall time of the controller's tick"},
        }),
    )
}

/// The embedding schedule of a terrain course: each stretch's ground row from its start
/// (before the first segment, the pool ground whose surface the course has).
pub fn env_schedule(
    policy: &Policy<'_>,
    pool: &strider_sim::family::Pool,
    ground: &strider_sim::ground::GroundDesc,
) -> Result<Vec<(f64, u16)>> {
    if ground.segments.is_empty() {
        bail!(
            "--switch-env: ground `{}` has no terrain segments",
            ground.name
        );
    }
    let course = pool.course_of(ground);
    if course.first().is_some_and(|s| s.ground == ground.name) {
        bail!(
            "the surface of `{}` before its first segment is no pool ground's; give it a segment from x = -1000",
            ground.name
        );
    }
    crate::tasks::course_ids(policy, &course)
}

/// A robot stand-in configuration for `policy` on `task`: perfect link, default deadline.
pub fn hil_config(
    policy: &Policy<'_>,
    task: &strider_sim::family::Task,
    episodes: usize,
    seed: u64,
) -> Result<HilConfig> {
    let (robot, ground) = crate::tasks::task_ids(policy, task)?;
    Ok(hil_config_ids(policy, robot, ground, episodes, seed))
}

/// [`hil_config`] from embedding rows.
pub fn hil_config_ids(
    policy: &Policy<'_>,
    robot_id: u16,
    ground_id: u16,
    episodes: usize,
    seed: u64,
) -> HilConfig {
    // The robot's own graph's period (a multi-graph blob's robots may differ).
    let period_us = policy
        .manifest
        .graph_of_robot(robot_id)
        .map_or(policy.manifest.control_period_us, |g| g.control_period_us)
        as u64;
    HilConfig {
        period_us,
        deadline_us: period_us * 3 / 4,
        episodes,
        seed,
        robot_id,
        ground_id,
        faults: FaultConfig::default(),
        record_actions: false,
        startup_timeout_us: 10_000_000,
        ground_schedule: Vec::new(),
        switch_lag_m: 0.0,
        estimate_ground: false,
    }
}

/// Runs `config.episodes` episodes against the firmware under QEMU; returns the robot's
/// report and the firmware's (footprints, instructions per step).
pub fn run_qemu(
    firmware: &Path,
    blob: &Path,
    env: &mut Env,
    config: &HilConfig,
    capture: Option<&mut Capture>,
    progress: impl FnMut(usize, &strider_sim::hil::EpisodeReport),
) -> Result<(Result<HilReport, HilError>, serde_json::Value)> {
    let mut q = crate::hil::qemu::Qemu::start(firmware, blob)?;
    let stream = q.accept(Duration::from_secs(20))?;
    let mut t = Tcp::new(stream, Duration::from_secs(5))?;
    let r = strider_sim::hil::run(env, &mut t, config, capture, progress);
    drop(t);
    let fw = q.finish()?;
    Ok((r, fw))
}

/// Where `cargo build --release` in `firmware_dir` puts the firmware ELF: under
/// `target_dir` (`CARGO_TARGET_DIR`) when set, else in the workspace's `target/firmware/`
/// (the firmware's own `.cargo/config.toml`).
pub fn firmware_elf(firmware_dir: &Path, target_dir: Option<&Path>) -> PathBuf {
    let target = match target_dir {
        Some(t) => t.to_path_buf(),
        None => firmware_dir.join("../../target/firmware"),
    };
    target.join("thumbv7em-none-eabihf/release/strider-firmware")
}

/// The firmware of this source tree, built first (`cargo build --release` in
/// `runtime/firmware`, a no-op when it is fresh; it needs the `thumbv7em-none-eabihf`
/// target). Honours `CARGO_TARGET_DIR`.
pub fn default_firmware() -> Result<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/firmware");
    if !dir.join("Cargo.toml").exists() {
        bail!(
            "no firmware source at {}: pass --firmware ELF",
            dir.display()
        );
    }
    // A relative target directory would be taken relative to the firmware's directory.
    let target_dir = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(t) if !t.is_empty() => Some(std::path::absolute(PathBuf::from(t))?),
        _ => None,
    };
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut build = Command::new(cargo);
    build.args(["build", "--release"]).current_dir(&dir);
    if let Some(t) = &target_dir {
        build.env("CARGO_TARGET_DIR", t);
    }
    let out = build
        .output()
        .context("cannot run cargo to build the firmware")?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "cannot build the firmware in {} (it needs `rustup target add thumbv7em-none-eabihf`): {}",
            dir.display(),
            err.lines().find(|l| l.starts_with("error")).unwrap_or("cargo failed")
        );
    }
    let elf = firmware_elf(&dir, target_dir.as_deref());
    if !elf.exists() {
        bail!("the firmware build wrote no {}", elf.display());
    }
    Ok(elf)
}
