//! `strider hil` and `strider controller`: hardware-in-the-loop runs with the simulator as
//! the robot on the bus (`strider_sim::hil`) and the runtime as the controller — in this
//! process, in another process over TCP, or as firmware on an emulated Cortex-M4F (QEMU).

use crate::util::load_pool;
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use serde_json::json;
use std::io::Read;
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use strider_runtime::blob::Policy;
use strider_runtime::controller::{Controller, ControllerConfig, TickMode};
use strider_runtime::protocol::{encode_serial, SerialDecoder, MAX_SERIAL_FRAME};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::hil::capture::Capture;
use strider_sim::hil::faults::FaultConfig;
use strider_sim::hil::transport::{Inproc, LinkError, Tcp, Transport};
use strider_sim::hil::{percentiles, HilConfig, HilError, HilReport};

/// Where the controller runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TransportKind {
    /// In this process, lock-step on virtual time (deterministic).
    Inproc,
    /// A `strider controller` process over TCP on 127.0.0.1 (wall clock).
    Tcp,
    /// The firmware on an emulated Cortex-M4F (qemu-system-arm, mps2-an386), over its UART.
    Qemu,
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
    /// Where the controller runs.
    #[arg(long, value_enum, default_value = "inproc")]
    transport: TransportKind,
    /// Episodes.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Episode seed base (episode k uses SEED + k, as `strider eval`).
    #[arg(long, default_value_t = crate::eval::EVAL_SEED)]
    seed: u64,
    /// Percentage of frames dropped, each direction.
    #[arg(long, default_value_t = 0.0)]
    drop_pct: f64,
    /// Percentage of frames with one bit flipped, each direction.
    #[arg(long, default_value_t = 0.0)]
    corrupt_pct: f64,
    /// Extra delay of every frame, ms.
    #[arg(long, default_value_t = 0.0)]
    delay_ms: f64,
    /// Jitter on the delay, ± ms.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Seed of the fault injector.
    #[arg(long, default_value_t = 1)]
    fault_seed: u64,
    /// Commands must arrive within this long after the sensors, ms (default: 3/4 of a
    /// period; 100 for qemu, whose emulated UART is slower than real time).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// When the controller ticks (inproc and the spawned tcp controller).
    #[arg(long, value_enum, default_value = "sensor-set")]
    tick: Tick,
    /// tcp: connect to a running `strider controller` at this address instead of spawning one.
    #[arg(long)]
    connect: Option<String>,
    /// qemu: the firmware ELF (default: the one `cargo build` puts under target/firmware).
    #[arg(long)]
    firmware: Option<PathBuf>,
    /// Terrain course: switch the ground embedding at each segment boundary (a TaskSelect
    /// with the segment's ground as the robot crosses it).
    #[arg(long)]
    switch_env: bool,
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
    let bytes = crate::util::read_blob(&a.policy)?;
    let policy = crate::util::policy_of(&a.policy, &bytes)?;
    let pool = load_pool(a.pool.as_deref())?;
    let task = pool.task(&a.task).map_err(anyhow::Error::msg)?;
    let robot_id = policy
        .robot_id(&task.robot.name)
        .with_context(|| format!("the blob has no robot `{}`", task.robot.name))?;
    let schedule = if a.switch_env {
        if a.env_ground.is_some() {
            bail!("--switch-env and --env-ground exclude each other");
        }
        env_schedule(&policy, &pool, &task.ground)?
    } else {
        Vec::new()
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
    let period_us = policy.manifest.control_period_us as u64;
    let ms = |v: f64, name: &str| -> Result<u64> {
        if !(v.is_finite() && v >= 0.0) {
            bail!("--{name} must be a non-negative number of ms, got {v}");
        }
        Ok((v * 1000.0).round() as u64)
    };
    let faults = FaultConfig {
        drop_pct: a.drop_pct,
        corrupt_pct: a.corrupt_pct,
        delay_us: ms(a.delay_ms, "delay-ms")?,
        jitter_us: ms(a.jitter_ms, "jitter-ms")?,
        seed: a.fault_seed,
    };
    faults.validate().map_err(anyhow::Error::msg)?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let config = HilConfig {
        period_us,
        deadline_us: match a.deadline_ms {
            Some(d) => ms(d, "deadline-ms")?,
            // QEMU's emulated UART is slower than the period (see the README): the robot
            // waits for each cycle's commands, lock-step, instead of holding a deadline.
            None if a.transport == TransportKind::Qemu => 100_000,
            None => period_us * 3 / 4,
        },
        episodes: a.episodes,
        seed: a.seed,
        robot_id,
        ground_id,
        faults,
        record_actions: false,
        startup_timeout_us: 10_000_000,
        ground_schedule: schedule,
    };
    let mut env = Env::new(&task.robot, &task.ground, EnvConfig::default(), a.seed);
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
    let (result, extra) = match a.transport {
        TransportKind::Inproc => run_inproc(
            policy,
            a.tick.into(),
            &mut env,
            &config,
            capture.as_mut(),
            progress,
        ),
        TransportKind::Tcp => {
            let mut child = None;
            let addr = match &a.connect {
                Some(addr) => addr.clone(),
                None => {
                    let (c, addr) = spawn_controller(&a.policy, a.tick)?;
                    child = Some(ChildGuard(c));
                    addr
                }
            };
            let stream = connect_retry(&addr, Duration::from_secs(10))?;
            let mut t = Tcp::new(stream, Duration::from_secs(2))?;
            let r = strider_sim::hil::run(&mut env, &mut t, &config, capture.as_mut(), progress);
            drop(t);
            let controller = match child {
                Some(mut g) => g.finish()?,
                None => serde_json::Value::Null,
            };
            (r, json!({ "controller": controller }))
        }
        TransportKind::Qemu => {
            let firmware = match &a.firmware {
                Some(f) => f.clone(),
                None => default_firmware()?,
            };
            let (r, fw) = run_qemu(
                &firmware,
                &a.policy,
                &mut env,
                &config,
                capture.as_mut(),
                progress,
            )?;
            (r, json!({ "firmware": fw }))
        }
    };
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
    let out = report_json(&report, &a, wall, extra, error.as_deref());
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

fn counters_json(c: &strider_runtime::controller::Counters) -> serde_json::Value {
    json!({
        "ticks": c.ticks, "policy_ticks": c.policy_ticks, "overruns": c.overruns,
        "incomplete_ticks": c.incomplete_ticks, "stale": c.stale, "faults": c.faults,
        "rejected_frames": c.rejected_frames, "messages": c.messages,
    })
}

fn report_json(
    r: &HilReport,
    a: &HilArgs,
    wall_s: f64,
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
        "transport": format!("{:?}", a.transport).to_lowercase(),
        "episodes": r.episodes,
        "mean_return": mean,
        "mean_length": len,
        "cycles": r.cycles,
        "frames_sent": r.frames_sent,
        "frames_received": r.frames_received,
        "frames_rejected": r.frames_rejected,
        "deadline_misses": r.deadline_misses,
        "safe_cycles": r.safe_cycles,
        "faults_raised": r.faults_raised,
        "recoveries": r.recoveries,
        "task_switches": r.task_switches,
        "injected": {"to_controller": r.injected_out, "to_robot": r.injected_in},
        "round_trip_us": {"p50": p50, "p99": p99, "max": max, "samples": r.round_trip_us.len()},
        "wall_s": wall_s,
        "control_rate_hz": rate,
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
    if let Some(c) = v.get("controller").filter(|c| !c.is_null()) {
        println!("controller: {c}");
    }
    if let Some(fw) = v.get("firmware").filter(|c| !c.is_null()) {
        println!("firmware: {fw}");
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
fn spawn_controller(policy: &Path, tick: Tick) -> Result<(Child, String)> {
    let exe = std::env::current_exe().context("cannot find the strider executable")?;
    let tick = match tick {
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
        .arg("--policy")
        .arg(policy)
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

/// Runs `config.episodes` episodes against the runtime's controller in this process, on
/// virtual time; returns the robot's report and the controller's counters and tick times.
pub fn run_inproc(
    policy: Policy<'_>,
    tick: TickMode,
    env: &mut Env,
    config: &HilConfig,
    capture: Option<&mut Capture>,
    progress: impl FnMut(usize, &strider_sim::hil::EpisodeReport),
) -> (Result<HilReport, HilError>, serde_json::Value) {
    let mut cc = ControllerConfig::for_period(config.period_us as u32);
    cc.tick = tick;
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

/// The embedding schedule of a terrain course: each segment's ground row from its start
/// (the course's own surface before the first segment is the pool ground it equals).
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
    let id = |name: &str| {
        policy
            .ground_id(name)
            .with_context(|| format!("the blob has no ground `{name}`"))
    };
    let base = pool
        .grounds
        .iter()
        .find(|g| g.segments.is_empty() && g.surface == ground.surface)
        .with_context(|| {
            format!(
                "the surface of `{}` before its first segment is no pool ground's; give it a segment from x = -1000",
                ground.name
            )
        })?;
    let mut v = vec![(f64::NEG_INFINITY, id(&base.name)?)];
    for s in &ground.segments {
        v.push((s.x_start, id(&s.ground)?));
    }
    Ok(v)
}

/// A robot stand-in configuration for `policy` on `task`: perfect link, default deadline.
pub fn hil_config(
    policy: &Policy<'_>,
    task: &strider_sim::family::Task,
    episodes: usize,
    seed: u64,
) -> Result<HilConfig> {
    let (robot, ground) = crate::util::task_ids(policy, task)?;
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
    let period_us = policy.manifest.control_period_us as u64;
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
    let mut q = crate::qemu::Qemu::start(firmware, blob)?;
    let stream = q.accept(Duration::from_secs(20))?;
    let mut t = Tcp::new(stream, Duration::from_secs(5))?;
    let r = strider_sim::hil::run(env, &mut t, config, capture, progress);
    drop(t);
    let fw = q.finish()?;
    Ok((r, fw))
}

/// The firmware `cargo build --release` in `runtime/firmware` writes.
pub fn default_firmware() -> Result<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let f = root.join("target/firmware/thumbv7em-none-eabihf/release/strider-firmware");
    if !f.exists() {
        bail!(
            "no firmware at {}: build it with `cargo build --release` in runtime/firmware, or pass --firmware",
            f.display()
        );
    }
    Ok(f)
}

/// Options of `controller`.
#[derive(Args)]
pub struct ControllerArgs {
    /// Address to listen on, `127.0.0.1:PORT` (port 0 = any free port; the chosen address
    /// is printed on stderr as `listening on ADDR`).
    #[arg(long)]
    listen: String,
    /// The policy blob.
    #[arg(long)]
    policy: PathBuf,
    /// When the controller ticks.
    #[arg(long, value_enum, default_value = "sensor-set")]
    tick: Tick,
    /// Safe-state damping (effort = −damping × joint velocity).
    #[arg(long, default_value_t = 0.0)]
    safe_damping: f32,
    /// Give up if no robot connects, or a connected one is silent, for this long (s).
    #[arg(long, default_value_t = 30.0)]
    idle_timeout_s: f64,
    /// Print the closing report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Runs `controller`: serves one robot connection at the blob's control rate on the wall
/// clock, then prints its counters.
pub fn controller(a: ControllerArgs) -> Result<()> {
    let bytes = crate::util::read_blob(&a.policy)?;
    let policy = crate::util::policy_of(&a.policy, &bytes)?;
    if !(a.idle_timeout_s.is_finite() && a.idle_timeout_s > 0.0) {
        bail!("--idle-timeout-s must be positive");
    }
    let idle = Duration::from_secs_f64(a.idle_timeout_s);
    let listener =
        TcpListener::bind(&a.listen).with_context(|| format!("cannot listen on {}", a.listen))?;
    eprintln!("listening on {}", listener.local_addr()?);
    listener.set_nonblocking(true)?;
    let waited = Instant::now();
    let (stream, peer) = loop {
        match listener.accept() {
            Ok(s) => break s,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if waited.elapsed() > idle {
                    bail!("no robot connected within {:?}", idle);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            Err(e) => return Err(e.into()),
        }
    };
    stream.set_nonblocking(false)?;
    let mut link = Tcp::new(stream, idle)?;
    let mut cfg = ControllerConfig::for_period(policy.manifest.control_period_us);
    cfg.tick = a.tick.into();
    cfg.safe_damping = a.safe_damping;
    let start = Instant::now();
    let mut ctrl = Controller::new(policy, cfg, link.now());
    let mut decoder = SerialDecoder::new();
    let mut tick_us: Vec<u64> = Vec::new();
    let mut rx = Vec::new();
    let reason = 'serve: loop {
        // Send everything due.
        loop {
            let ticks = ctrl.counters().ticks;
            let t0 = Instant::now();
            let Some(msg) = ctrl.poll(link.now()) else {
                break;
            };
            if ctrl.counters().ticks != ticks {
                tick_us.push(t0.elapsed().as_micros() as u64);
            }
            let mut f = [0u8; MAX_SERIAL_FRAME];
            if let Ok(n) = encode_serial(&msg, &mut f) {
                if let Err(e) = link.send(&f[..n]) {
                    break 'serve format!("robot disconnected ({e})");
                }
            }
        }
        match link.wait(ctrl.poll_at(), &mut rx) {
            Ok(()) => {
                let t = link.now();
                for b in rx.drain(..) {
                    match decoder.feed(b) {
                        Some(Ok(m)) => ctrl.on_message(m, t),
                        Some(Err(_)) => ctrl.on_rejected_frame(),
                        None => {}
                    }
                }
            }
            Err(LinkError::Closed(why)) => break format!("robot closed the link ({why})"),
            Err(e) => break e.to_string(),
        }
    };
    let c = ctrl.counters();
    let (p50, p99, max) = percentiles(&tick_us);
    let elapsed = start.elapsed().as_secs_f64();
    let report = json!({
        "peer": peer.to_string(),
        "ended": reason,
        "seconds": elapsed,
        "tick_rate_hz": c.ticks as f64 / elapsed.max(1e-9),
        "counters": counters_json(&c),
        "tick_us": {"p50": p50, "p99": p99, "max": max},
    });
    eprintln!("controller: {reason} after {} ticks", c.ticks);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
