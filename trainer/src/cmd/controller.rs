//! `strider controller`: the runtime as a controller on a TCP port, at the blob's control rate on the wall clock.

use super::hil::Tick;
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::net::TcpListener;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use strider::hil::counters_json;
use strider_runtime::controller::{Controller, ControllerConfig};
use strider_runtime::protocol::{encode_serial, SerialDecoder, MAX_SERIAL_FRAME};
use strider_sim::hil::percentiles;
use strider_sim::hil::transport::{LinkError, Tcp, Transport};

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
    #[arg(long, value_parser = crate::cmd::non_negative, default_value_t = 0.0)]
    safe_damping: f64,
    /// Give up if no robot connects, or a connected one is silent, for this long (s).
    #[arg(long, value_parser = crate::cmd::positive_number, default_value_t = 30.0)]
    idle_timeout_s: f64,
    /// Print the closing report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Runs `controller`: serves one robot connection at the blob's control rate on the wall
/// clock, then prints its counters.
pub fn run(a: ControllerArgs) -> Result<()> {
    let bytes = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &bytes)?;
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
    cfg.safe_damping = a.safe_damping as f32;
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
        "rx_overflow_bytes": link.overflow_bytes(),
    });
    eprintln!("controller: {reason} after {} ticks", c.ticks);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
