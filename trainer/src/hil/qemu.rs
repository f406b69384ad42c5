//! The QEMU transport's host side: starts `qemu-system-arm -machine mps2-an386` with the
//! firmware and the blob, gives the robot stand-in the firmware's UART0 as a TCP stream,
//! and reads the firmware's log (UART1) for its footprints and instruction counts.
//!
//! Instructions are counted with `-icount shift=0` (one instruction = 1 ns of virtual
//! time): the firmware times each tick with SysTick, and a boot calibration loop of known
//! instruction count gives instructions per SysTick count (40 on this board's 25 MHz clock).

use anyhow::{bail, Context, Result};
use serde_json::json;
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use strider_sim::hil::percentiles;

/// A running QEMU with the firmware.
pub struct Qemu {
    child: Child,
    listener: TcpListener,
    log: PathBuf,
}

impl Qemu {
    /// Starts QEMU; its UART0 connects back to a listener on 127.0.0.1.
    pub fn start(firmware: &Path, blob: &Path) -> Result<Qemu> {
        if !firmware.exists() {
            bail!("no firmware at {}", firmware.display());
        }
        let listener = TcpListener::bind("127.0.0.1:0").context("cannot listen on 127.0.0.1")?;
        let port = listener.local_addr()?.port();
        let log =
            std::env::temp_dir().join(format!("strider-qemu-{}-{port}.log", std::process::id()));
        let blob = std::fs::canonicalize(blob)
            .with_context(|| format!("cannot find {}", blob.display()))?;
        let child = Command::new("qemu-system-arm")
            .args(["-machine", "mps2-an386", "-cpu", "cortex-m4"])
            .args(["-nographic", "-monitor", "none", "-icount", "shift=0"])
            .arg("-kernel")
            .arg(firmware)
            .arg("-device")
            .arg(format!(
                "loader,file={},addr={:#010x},force-raw=on",
                blob.display(),
                strider_runtime::blob::FIRMWARE_BLOB_ADDRESS
            ))
            .arg("-serial")
            // nodelay: without it Nagle holds each command frame until our next ACK.
            .arg(format!("tcp:127.0.0.1:{port},nodelay=on"))
            .arg("-serial")
            .arg(format!("file:{}", log.display()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot start qemu-system-arm ({e}); install it with `apt-get install qemu-system-arm`"
                )
            })?;
        Ok(Qemu {
            child,
            listener,
            log,
        })
    }

    /// Waits for the firmware's UART to connect.
    pub fn accept(&mut self, within: Duration) -> Result<TcpStream> {
        self.listener.set_nonblocking(true)?;
        let deadline = Instant::now() + within;
        loop {
            match self.listener.accept() {
                Ok((s, _)) => {
                    s.set_nonblocking(false)?;
                    return Ok(s);
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(e.into()),
            }
            if let Some(status) = self.child.try_wait()? {
                let mut err = String::new();
                if let Some(mut s) = self.child.stderr.take() {
                    use std::io::Read;
                    let _ = s.read_to_string(&mut err);
                }
                bail!("qemu-system-arm exited ({status}) before connecting: {err}");
            }
            if Instant::now() > deadline {
                bail!("qemu-system-arm did not connect within {within:?}");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops QEMU and summarises the firmware's log.
    pub fn finish(mut self) -> Result<serde_json::Value> {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let text = std::fs::read_to_string(&self.log)
            .with_context(|| format!("cannot read the firmware log {}", self.log.display()))?;
        if std::env::var_os("STRIDER_KEEP_QEMU_LOG").is_none() {
            let _ = std::fs::remove_file(&self.log);
        }
        parse_log(&text)
    }
}

impl Drop for Qemu {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn field(line: &str, key: &str) -> Option<u64> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(key)?.strip_prefix('='))
        .and_then(|v| v.parse().ok())
}

/// The firmware log's summary (see `runtime/firmware/src/main.rs` for the lines).
pub fn parse_log(text: &str) -> Result<serde_json::Value> {
    if let Some(e) = text.lines().find(|l| l.starts_with("error")) {
        bail!("the firmware reported: {e}");
    }
    let boot = text
        .lines()
        .find(|l| l.starts_with("boot "))
        .context("the firmware log has no boot line")?;
    let calib = text
        .lines()
        .find(|l| l.starts_with("calib "))
        .context("the firmware log has no calibration line")?;
    let insns = field(calib, "insns").context("calib insns")? as f64;
    let ticks = field(calib, "systicks").context("calib systicks")? as f64;
    let per_tick = insns / ticks.max(1.0);
    let policy: Vec<u64> = text
        .lines()
        .filter(|l| l.starts_with("tick ") && field(l, "policy") == Some(1))
        .filter_map(|l| field(l, "systicks"))
        .map(|t| (t as f64 * per_tick).round() as u64)
        .collect();
    let stack = text
        .lines()
        .filter(|l| l.starts_with("stack "))
        .filter_map(|l| field(l, "high_water"))
        .max();
    let macs = field(boot, "macs").unwrap_or(0);
    let blob_len = boot
        .split_whitespace()
        .find_map(|w| w.strip_prefix("blob="))
        .and_then(|v| v.split('+').nth(1))
        .and_then(|v| v.parse::<u64>().ok());
    let (p50, p99, max) = percentiles(&policy);
    Ok(json!({
        "model": boot.split_whitespace().find_map(|w| w.strip_prefix("model=")),
        "blob_flash_bytes": blob_len,
        "firmware_flash_bytes": field(boot, "firmware_flash"),
        "static_ram_bytes": field(boot, "static_ram"),
        "stack_high_water_bytes": stack,
        "macs_per_step": macs,
        "policy_ticks": policy.len(),
        "instructions_per_step": {"p50": p50, "p99": p99, "max": max,
            "method": "qemu -icount shift=0, SysTick-timed, calibrated by a loop of known instruction count"},
        "instructions_per_mac": if macs > 0 { p50 as f64 / macs as f64 } else { f64::NAN },
        "instructions_per_systick": per_tick,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_firmware_log() {
        let log = "boot blob=0x00100000+1000 firmware_flash=70000 static_ram=21000 macs=500 model=GnnEmbedding\n\
                   calib insns=1000001 systicks=25000\n\
                   tick 1 systicks=9 policy=0\n\
                   tick 2 systicks=100 policy=1\n\
                   tick 3 systicks=110 policy=1\n\
                   stack high_water=3000\n";
        let v = parse_log(log).expect("parses");
        assert_eq!(v["policy_ticks"], 2);
        assert_eq!(v["blob_flash_bytes"], 1000);
        assert_eq!(v["stack_high_water_bytes"], 3000);
        assert_eq!(v["instructions_per_step"]["max"], 4400);
        assert!(parse_log("error no policy blob\n").is_err());
    }
}
