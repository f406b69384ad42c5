//! `strider hil`: the simulator as the robot on the bus against the runtime as the controller — in process, over TCP (a `strider controller` child), or the firmware under QEMU.

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use serde_json::json;
use std::io::Read;
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use strider::hil::can::{CanLink, CanSpec};
use strider::hil::{
    default_firmware, env_schedule, hil_config_ids, run_inproc, run_qemu, ControllerSetup,
};
use strider::tasks::load_pool;
use strider_runtime::blob::Policy;
use strider_runtime::controller::TickMode;
use strider_sim::env::{Env, EnvConfig};
use strider_sim::hil::capture::Capture;
use strider_sim::hil::faults::FaultConfig;
use strider_sim::hil::transport::Tcp;
use strider_sim::hil::{percentiles, HilConfig, HilError, HilReport};

/// Where the controller runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TransportKind {
    /// In this process, lock-step on virtual time (deterministic).
    Inproc,
    /// A `strider controller` process over TCP on 127.0.0.1 (wall clock).
    Tcp,
    /// The firmware on an emulated Cortex-M4F (qemu-system-arm, mps2-an386), over its UART.
    Qemu,
    /// A controller on a CAN bus (`slcan:PORT[@BITRATE]` or `socketcan:IFACE`; wall clock).
    Can(CanSpec),
}

impl std::str::FromStr for TransportKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "inproc" => Ok(TransportKind::Inproc),
            "tcp" => Ok(TransportKind::Tcp),
            "qemu" => Ok(TransportKind::Qemu),
            _ if s.starts_with("slcan:") || s.starts_with("socketcan:") => {
                s.parse().map(TransportKind::Can)
            }
            _ => Err(format!(
                "`{s}`: expected inproc, tcp, qemu, slcan:PORT[@BITRATE] or socketcan:IFACE"
            )),
        }
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TransportKind::Inproc => f.write_str("inproc"),
            TransportKind::Tcp => f.write_str("tcp"),
            TransportKind::Qemu => f.write_str("qemu"),
            TransportKind::Can(c) => write!(f, "{c}"),
        }
    }
}

/// When the controller ticks (see `strider_runtime::controller::TickMode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Tick {
    /// As soon as a complete sensor set has arrived (CANopen-style; lowest latency).
    SensorSet,
    /// On its own fixed-period clock, overruns counted and skipped (ros2_control-style).
    Timer,
}

impl From<Tick> for TickMode {
    fn from(t: Tick) -> TickMode {
        match t {
            Tick::SensorSet => TickMode::SensorSet,
            Tick::Timer => TickMode::Timer,
        }
    }
}

/// Options of `hil`.
#[derive(Args)]
pub struct HilArgs {
    /// The policy blob.
    #[arg(long)]
    policy: PathBuf,
    /// The task, `ROBOT:GROUND`.
    #[arg(long)]
    task: String,
    /// Where the controller runs: `inproc` (in this process, lock-step on virtual time),
    /// `tcp` (a `strider controller` child, or `--connect`), `qemu` (the firmware on an
    /// emulated Cortex-M4F), `slcan:PORT[@BITRATE]` (a Lawicel USB-CAN adapter; bit rate
    /// default 500000) or `socketcan:IFACE` (Linux SocketCAN) with a controller on that bus.
    #[arg(long, default_value = "inproc")]
    transport: TransportKind,
    /// Episodes.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 1)]
    episodes: usize,
    /// End each episode after at most this many control steps (default: the skeleton's
    /// rules, 1000): a HalfCheetah, which never falls, at 20 Hz takes 50 s of wall clock
    /// per 1000-step episode over a real-time link.
    #[arg(long, value_parser = crate::cmd::positive::<usize>)]
    max_steps: Option<usize>,
    /// Episode seed base (episode k uses SEED + k, as `strider eval`).
    #[arg(long, default_value_t = strider::eval::EVAL_SEED)]
    seed: u64,
    /// Percentage of frames dropped, each direction.
    #[arg(long, value_parser = crate::cmd::percent, default_value_t = 0.0)]
    drop_pct: f64,
    /// Percentage of frames with one bit flipped, each direction.
    #[arg(long, value_parser = crate::cmd::percent, default_value_t = 0.0)]
    corrupt_pct: f64,
    /// Extra delay of every frame, ms.
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    delay_ms: f64,
    /// Jitter on the delay, ± ms.
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Seed of the fault injector.
    #[arg(long, default_value_t = 1)]
    fault_seed: u64,
    /// Commands must arrive within this long after the sensors, ms (default: 3/4 of a
    /// period; 100 for qemu, whose emulated UART is slower than real time).
    #[arg(long, value_parser = crate::cmd::non_negative)]
    deadline_ms: Option<f64>,
    /// When the controller ticks (inproc and the spawned tcp controller).
    #[arg(long, value_enum, default_value = "sensor-set")]
    tick: Tick,
    /// The controller's loss tolerance (inproc and the spawned tcp controller).
    #[command(flatten)]
    tolerance: strider::hil::LossTolerance,
    /// tcp: connect to a running `strider controller` at this address instead of spawning one.
    #[arg(long)]
    connect: Option<String>,
    /// qemu: the firmware ELF (default: this source tree's, built first if needed; it honours
    /// CARGO_TARGET_DIR).
    #[arg(long)]
    firmware: Option<PathBuf>,
    /// How the ground embedding follows the ground. `label` (the default when the flag has
    /// no value; a terrain course): a TaskSelect with the segment's ground as the robot
    /// crosses each boundary. `estimate`: the robot sends no ground (TaskSelect ground
    /// 0xFFFF) and the controller picks it with the blob's ground estimator (`strider
    /// estimator`); the report scores its estimates against the ground under the torso.
    #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "label", conflicts_with = "env_ground")]
    switch_env: Option<SwitchEnv>,
    /// With `--switch-env`: switch when the torso is this far past a boundary, metres (the
    /// foot trails the torso onto the new ground).
    #[arg(long, default_value_t = 0.0, requires = "switch_env", value_parser = crate::cmd::non_negative)]
    switch_lag_m: f64,
    /// Ease a change of ground embedding over this many control cycles (0: switch at once);
    /// for the in-process controller and the one `--transport tcp` starts.
    #[arg(long, default_value_t = strider_runtime::controller::DEFAULT_GROUND_BLEND_CYCLES)]
    ground_blend_cycles: u16,
    /// Select this ground's embedding throughout, whatever the ground is.
    #[arg(long)]
    env_ground: Option<String>,
    /// Write every frame to this file in candump log format.
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `hil`.
pub fn run(a: HilArgs) -> Result<()> {
    let bytes = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &bytes)?;
    let pool = load_pool(a.pool.as_deref())?;
    let task = pool.task(&a.task).map_err(anyhow::Error::msg)?;
    let robot_id = policy
        .robot_id(&task.robot.name)
        .with_context(|| format!("the blob has no robot `{}`", task.robot.name))?;
    let config = robot_config(&a, &policy, &pool, &task, robot_id)?;
    let mut rules = EnvConfig::of(&task.robot);
    if let Some(n) = a.max_steps {
        rules.max_episode_steps = n;
    }
    let mut env = Env::new(&task.robot, &task.ground, rules, a.seed);
    let mut capture = match &a.capture {
        Some(p) => {
            Some(Capture::create(p).with_context(|| format!("cannot create {}", p.display()))?)
        }
        None => None,
    };
    let quiet = a.json;
    let progress = |k: usize, e: &strider_sim::hil::EpisodeReport| {
        if !quiet {
            eprintln!(
                "episode {k}: return {:.1}, length {}, {}",
                e.ret, e.length, e.end
            );
        }
    };
    let started = Instant::now();
    let (result, extra) = run_transport(&a, policy, &mut env, &config, capture.as_mut(), progress)?;
    if let Some(c) = capture {
        c.finish().context("cannot write the capture")?;
    }
    let wall = started.elapsed().as_secs_f64();
    let (report, error) = match result {
        Ok(r) => (r, None),
        Err(HilError::Link {
            error,
            cycles,
            report,
        }) => (
            *report,
            Some(format!("{error} (after {cycles} control cycles)")),
        ),
        Err(e) => return Err(e.into()),
    };
    let out = report_json(
        &report,
        &a,
        (wall, config.period_us),
        extra,
        error.as_deref(),
    );
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_report(&out);
    }
    if let Some(e) = error {
        bail!("{e}");
    }
    Ok(())
}

fn report_json(
    r: &HilReport,
    a: &HilArgs,
    (wall_s, period_us): (f64, u64),
    extra: serde_json::Value,
    error: Option<&str>,
) -> serde_json::Value {
    let n = r.episodes.len().max(1) as f64;
    let mean = r.episodes.iter().map(|e| e.ret).sum::<f64>() / n;
    let len = r.episodes.iter().map(|e| e.length as f64).sum::<f64>() / n;
    let (p50, p99, max) = percentiles(&r.round_trip_us);
    let rate = r.cycles as f64 / wall_s.max(1e-9);
    let mut v = json!({
        "task": a.task,
        "transport": a.transport.to_string(),
        "episodes": r.episodes,
        "mean_return": mean,
        "mean_length": len,
        "cycles": r.cycles,
        "frames_sent": r.frames_sent,
        "frames_received": r.frames_received,
        "frames_rejected": r.frames_rejected,
        "rx_overflow_bytes": r.rx_overflow_bytes,
        "deadline_misses": r.deadline_misses,
        "safe_cycles": r.safe_cycles,
        "faults_raised": r.faults_raised,
        "recoveries": r.recoveries,
        "task_switches": r.task_switches,
        "ground_estimates": (a.switch_env == Some(SwitchEnv::Estimate)).then(|| json!({
            "cycles": r.estimates.cycles, "correct": r.estimates.correct,
            "accuracy": r.estimates.accuracy(), "crossings": r.estimates.crossings,
            "resolved": r.estimates.resolved, "delay_steps": r.estimates.mean_delay(),
        })),
        "injected": {"to_controller": r.injected_out, "to_robot": r.injected_in},
        "round_trip_us": {"p50": p50, "p99": p99, "max": max, "samples": r.round_trip_us.len()},
        "wall_s": wall_s,
        "control_rate_hz": rate,
        "period_us": period_us,
        "error": error,
    });
    if let (Some(o), Some(e)) = (v.as_object_mut(), extra.as_object()) {
        for (k, x) in e {
            o.insert(k.clone(), x.clone());
        }
    }
    v
}

fn print_report(v: &serde_json::Value) {
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let u = |k: &str| v[k].as_u64().unwrap_or(0);
    println!(
        "{} on {}: mean return {:.1}, mean length {:.1} over {} episode(s)",
        v["task"].as_str().unwrap_or(""),
        v["transport"].as_str().unwrap_or(""),
        f("mean_return"),
        f("mean_length"),
        v["episodes"].as_array().map_or(0, |e| e.len())
    );
    for e in v["episodes"].as_array().into_iter().flatten() {
        println!(
            "  return {:>8.1}  length {:>5}  {}",
            e["ret"].as_f64().unwrap_or(f64::NAN),
            e["length"],
            e["end"].as_str().unwrap_or("")
        );
    }
    println!(
        "frames: sent {}, received {}, rejected {}; deadline misses {}; faults raised {} (recovered {}); safe cycles {}",
        u("frames_sent"),
        u("frames_received"),
        u("frames_rejected"),
        u("deadline_misses"),
        u("faults_raised"),
        u("recoveries"),
        u("safe_cycles"),
    );
    let rt = &v["round_trip_us"];
    println!(
        "round trip (sensors sent → last command received): p50 {} µs, p99 {} µs, max {} µs; {:.1} cycles/s",
        rt["p50"], rt["p99"], rt["max"],
        f("control_rate_hz")
    );
    if let Some(s) = v.get("step_ns").filter(|s| !s.is_null()) {
        println!(
            "controller tick (host): p50 {} ns, p99 {} ns, max {} ns",
            s["p50"], s["p99"], s["max"]
        );
    }
    if let Some(g) = v.get("ground_estimates").filter(|g| !g.is_null()) {
        println!(
            "ground estimates: {:.3} of {} cycles right; {} of {} boundary crossings named, after {:.1} cycles on average",
            g["accuracy"].as_f64().unwrap_or(f64::NAN),
            g["cycles"],
            g["resolved"],
            g["crossings"],
            g["delay_steps"].as_f64().unwrap_or(f64::NAN)
        );
    }
    for key in ["controller", "firmware", "can"] {
        if let Some(c) = v.get(key).filter(|c| !c.is_null()) {
            let mut fields = Vec::new();
            flatten("", c, &mut fields);
            println!("{key}: {}", fields.join(", "));
        }
    }
}

/// `v`'s scalar fields as `name value` (nested names joined with dots), for the human
/// report; the JSON report keeps the structure.
fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&name, x, out);
            }
        }
        serde_json::Value::String(s) => out.push(format!("{prefix} {s}")),
        serde_json::Value::Null => {}
        x => out.push(format!("{prefix} {x}")),
    }
}

/// Kills the child on drop, so an error never leaves a controller or QEMU behind.
struct ChildGuard(Child);

impl ChildGuard {
    /// Waits for the child to exit (it does when the link closes) and returns its JSON
    /// report from stdout.
    fn finish(&mut self) -> Result<serde_json::Value> {
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(_status) = self.0.try_wait()? {
                break;
            }
            if Instant::now() > deadline {
                let _ = self.0.kill();
                bail!("the controller did not exit within 5 s of the link closing");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut out = String::new();
        if let Some(s) = self.0.stdout.as_mut() {
            s.read_to_string(&mut out)?;
        }
        Ok(serde_json::from_str(&out).unwrap_or(serde_json::Value::String(out)))
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// Spawns `strider controller` on a free port; returns it and its address.
fn spawn_controller(a: &HilArgs) -> Result<(Child, String)> {
    let exe = std::env::current_exe().context("cannot find the strider executable")?;
    let tick = match a.tick {
        Tick::SensorSet => "sensor-set",
        Tick::Timer => "timer",
    };
    let mut child = Command::new(exe)
        .args([
            "controller",
            "--listen",
            "127.0.0.1:0",
            "--json",
            "--tick",
            tick,
        ])
        .args(a.tolerance.flags())
        .args(["--ground-blend-cycles", &a.ground_blend_cycles.to_string()])
        .arg("--policy")
        .arg(&a.policy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("cannot start `strider controller`")?;
    // It prints `listening on ADDR` on stderr first.
    let mut err = child.stderr.take().context("no stderr")?;
    let mut line = Vec::new();
    let mut b = [0u8; 1];
    while err.read(&mut b)? == 1 && b[0] != b'\n' {
        line.push(b[0]);
    }
    let line = String::from_utf8_lossy(&line).to_string();
    let Some(addr) = line.strip_prefix("listening on ") else {
        let _ = child.kill();
        bail!("`strider controller` did not start: {line}");
    };
    let addr = addr.trim().to_string();
    // Pass the rest of its stderr through.
    std::thread::spawn(move || {
        let _ = std::io::copy(&mut err, &mut std::io::stderr());
    });
    Ok((child, addr))
}

fn connect_retry(addr: &str, within: Duration) -> Result<TcpStream> {
    let deadline = Instant::now() + within;
    loop {
        match TcpStream::connect(addr) {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() > deadline => {
                return Err(e)
                    .with_context(|| format!("cannot connect to the controller at {addr}"))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// How `--switch-env` follows the ground.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SwitchEnv {
    /// The robot names each segment's ground.
    Label,
    /// The controller estimates the ground.
    Estimate,
}

/// The robot stand-in's configuration from the flags: the embedding rows (or the course's
/// ground schedule with `--switch-env`), the link's faults, the deadline.
fn robot_config(
    a: &HilArgs,
    policy: &Policy<'_>,
    pool: &strider_sim::family::Pool,
    task: &strider_sim::family::Task,
    robot_id: u16,
) -> Result<HilConfig> {
    let estimate = a.switch_env == Some(SwitchEnv::Estimate);
    if estimate && policy.manifest.estimator.is_none() {
        bail!("--switch-env estimate: the blob has no ground estimator (fit one with `strider estimator`)");
    }
    let schedule = match a.switch_env {
        Some(SwitchEnv::Label) => env_schedule(policy, pool, &task.ground)?,
        // On a uniform ground the estimates are scored against the task's ground.
        Some(SwitchEnv::Estimate) if task.ground.segments.is_empty() => Vec::new(),
        Some(SwitchEnv::Estimate) => env_schedule(policy, pool, &task.ground)?,
        None => Vec::new(),
    };
    let ground_id = match (&a.env_ground, schedule.first()) {
        (_, Some(first)) => first.1,
        (Some(name), None) => policy
            .ground_id(name)
            .with_context(|| format!("--env-ground: the blob has no ground `{name}`"))?,
        (None, None) => policy.ground_id(&task.ground.name).with_context(|| {
            format!(
                "the blob has no ground `{}` (for a terrain course, pass --switch-env or --env-ground NAME)",
                task.ground.name
            )
        })?,
    };
    // Flag values are checked by their parsers (non-negative, finite).
    let ms = |v: f64| (v * 1000.0).round() as u64;
    let faults = FaultConfig {
        drop_pct: a.drop_pct,
        corrupt_pct: a.corrupt_pct,
        delay_us: ms(a.delay_ms),
        jitter_us: ms(a.jitter_ms),
        seed: a.fault_seed,
    };
    faults.validate().map_err(anyhow::Error::msg)?;
    let mut config = hil_config_ids(policy, robot_id, ground_id, a.episodes, a.seed);
    match a.deadline_ms {
        Some(d) => config.deadline_us = ms(d),
        // QEMU's emulated UART is slower than the period (docs/hil.md): the robot waits for
        // each cycle's commands, lock-step, instead of holding a deadline.
        None if a.transport == TransportKind::Qemu => config.deadline_us = 100_000,
        None => {}
    }
    config.faults = faults;
    config.ground_schedule = schedule;
    config.switch_lag_m = a.switch_lag_m;
    config.estimate_ground = estimate;
    Ok(config)
}

/// Runs the episodes over the chosen transport; returns the robot's result and what the
/// other side reported (the controller's counters, or the firmware's footprint).
fn run_transport(
    a: &HilArgs,
    policy: Policy<'_>,
    env: &mut Env,
    config: &HilConfig,
    capture: Option<&mut Capture>,
    progress: impl FnMut(usize, &strider_sim::hil::EpisodeReport),
) -> Result<(Result<HilReport, HilError>, serde_json::Value)> {
    let own_controller = a.transport == TransportKind::Inproc
        || (a.transport == TransportKind::Tcp && a.connect.is_none());
    if a.ground_blend_cycles != 0 && !own_controller {
        bail!(
            "--ground-blend-cycles sets the controller this command starts (`--transport inproc`, or `tcp` without `--connect`); give it to that controller instead"
        );
    }
    Ok(match &a.transport {
        TransportKind::Inproc => {
            let setup = ControllerSetup {
                tick: a.tick.into(),
                tolerance: a.tolerance,
                ground_blend_cycles: a.ground_blend_cycles,
            };
            run_inproc(policy, setup, env, config, capture, progress)
        }
        TransportKind::Tcp => {
            let mut child = None;
            let addr = match &a.connect {
                Some(addr) => addr.clone(),
                None => {
                    let (c, addr) = spawn_controller(a)?;
                    child = Some(ChildGuard(c));
                    addr
                }
            };
            let stream = connect_retry(&addr, Duration::from_secs(10))?;
            let mut t = Tcp::new(stream, Duration::from_secs(2))?;
            let r = strider_sim::hil::run(env, &mut t, config, capture, progress);
            drop(t);
            let controller = match child {
                Some(mut g) => g.finish()?,
                None => serde_json::Value::Null,
            };
            (r, json!({ "controller": controller }))
        }
        TransportKind::Can(spec) => {
            let mut link = CanLink::open(spec, Duration::from_secs(2))?;
            let r = strider_sim::hil::run(env, &mut link, config, capture, progress);
            (r, json!({ "can": link.report() }))
        }
        TransportKind::Qemu => {
            let firmware = match &a.firmware {
                Some(f) => f.clone(),
                None => default_firmware()?,
            };
            let (r, fw) = run_qemu(&firmware, &a.policy, env, config, capture, progress)?;
            (r, json!({ "firmware": fw }))
        }
    })
}
