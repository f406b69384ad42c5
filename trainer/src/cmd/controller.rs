//! `strider controller`: the runtime as a controller on a TCP port or a CAN bus, at the blob's control rate on the wall clock.

use super::hil::Tick;
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::net::TcpListener;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use strider::hil::can::{CanLink, CanSpec};
use strider::hil::counters_json;
use strider_runtime::controller::{Controller, ControllerConfig, Counters};
use strider_runtime::protocol::{encode_serial, SerialDecoder, MAX_SERIAL_FRAME};
use strider_sim::hil::percentiles;
use strider_sim::hil::transport::{LinkError, Tcp, Transport};

/// Options of `controller`.
#[derive(Args)]
pub struct ControllerArgs {
    /// TCP address to listen on, `127.0.0.1:PORT` (port 0 = any free port; the chosen
    /// address is printed on stderr as `listening on ADDR`).
    #[arg(long, required_unless_present = "can", conflicts_with = "can")]
    listen: Option<String>,
    /// A CAN bus instead: `slcan:PORT[@BITRATE]` (a Lawicel USB-CAN adapter; bit rate
    /// default 500000) or `socketcan:IFACE` (Linux SocketCAN). `on bus LINK` is printed on
    /// stderr once it is open.
    #[arg(long)]
    can: Option<CanSpec>,
    /// The policy blob.
    #[arg(long)]
    policy: PathBuf,
    /// When the controller ticks.
    #[arg(long, value_enum, default_value = "sensor-set")]
    tick: Tick,
    /// `--tick sensor-set`: give up on an incomplete sensor set this long after its first
    /// frame, ms (default: a quarter period). Raise it on a link slower than a quarter period.
    #[arg(long, value_parser = crate::cmd::positive_number)]
    set_wait_ms: Option<f64>,
    /// A sensor reading older than this is stale and stops the robot, ms (default: 1.5
    /// periods). Raise it with `--set-wait-ms` for lock-step runs on a slow link.
    #[arg(long, value_parser = crate::cmd::positive_number)]
    sensor_timeout_ms: Option<f64>,
    #[command(flatten)]
    tolerance: strider::hil::LossTolerance,
    /// Ease a change of ground embedding over this many control cycles (0: switch at once).
    #[arg(long, default_value_t = strider_runtime::controller::DEFAULT_GROUND_BLEND_CYCLES)]
    ground_blend_cycles: u16,
    /// Safe-state damping (effort = −damping × joint velocity).
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    safe_damping: f64,
    /// Give up if no robot connects, or a connected one is silent, for this long (s).
    #[arg(long, value_parser = crate::cmd::positive_number, default_value_t = 30.0)]
    idle_timeout_s: f64,
    /// Print the closing report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Runs `controller`: serves one robot at the blob's control rate on the wall clock, then
/// prints its counters.
pub fn run(a: ControllerArgs) -> Result<()> {
    let bytes = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &bytes)?;
    let idle = Duration::from_secs_f64(a.idle_timeout_s);
    let mut cfg = ControllerConfig::for_period(policy.manifest.control_period_us);
    cfg.tick = a.tick.into();
    cfg.safe_damping = a.safe_damping as f32;
    cfg.ground_blend_cycles = a.ground_blend_cycles;
    a.tolerance.apply(&mut cfg);
    let us = |ms: f64| (ms * 1000.0).round() as u64;
    if let Some(ms) = a.set_wait_ms {
        cfg.set_wait_us = us(ms);
    }
    if let Some(ms) = a.sensor_timeout_ms {
        cfg.sensor_timeout_us = us(ms);
    }
    let (served, peer, link_report) = match (&a.listen, &a.can) {
        (_, Some(spec)) => {
            let mut link = CanLink::open(spec, idle)?;
            eprintln!("on bus {spec}");
            let ctrl = Controller::new(policy, cfg, link.now());
            let served = serve(&mut link, ctrl);
            (served, spec.to_string(), link.report())
        }
        (Some(addr), None) => {
            let (mut link, peer) = accept(addr, idle)?;
            let ctrl = Controller::new(policy, cfg, link.now());
            let served = serve(&mut link, ctrl);
            (served, peer, serde_json::Value::Null)
        }
        (None, None) => bail!("name the link: --listen ADDR or --can LINK"),
    };
    let c = served.counters;
    let (p50, p99, max) = percentiles(&served.tick_us);
    let report = json!({
        "peer": peer,
        "ended": served.reason,
        "seconds": served.seconds,
        "tick_rate_hz": c.ticks as f64 / served.seconds.max(1e-9),
        "counters": counters_json(&c),
        "tick_us": {"p50": p50, "p99": p99, "max": max},
        "rx_overflow_bytes": served.overflow_bytes,
        "can": link_report,
    });
    eprintln!("controller: {} after {} ticks", served.reason, c.ticks);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

/// Waits (up to `idle`) for one robot to connect on `addr`; returns its link and address.
fn accept(addr: &str, idle: Duration) -> Result<(Tcp, String)> {
    let listener = TcpListener::bind(addr).with_context(|| format!("cannot listen on {addr}"))?;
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
    Ok((Tcp::new(stream, idle)?, peer.to_string()))
}

/// How a served link ended.
struct Served {
    reason: String,
    seconds: f64,
    counters: Counters,
    tick_us: Vec<u64>,
    overflow_bytes: u64,
}

/// Runs `ctrl` on `link` until the link closes or falls silent.
fn serve(link: &mut impl Transport, mut ctrl: Controller<'_>) -> Served {
    let start = Instant::now();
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
    Served {
        reason,
        seconds: start.elapsed().as_secs_f64(),
        counters: ctrl.counters(),
        tick_us,
        overflow_bytes: link.overflow_bytes(),
    }
}
