//! CAN links: the CAN 2.0 frames of `runtime/PROTOCOL.md` on a real bus, through a Lawicel
//! ("slcan") serial adapter such as a CANable or USBtin, or through Linux SocketCAN.
//!
//! The robot stand-in and the controller speak serial frames to a [`Transport`]; a
//! [`CanLink`] translates at its edge. Each outgoing serial frame is decoded and goes on the
//! bus as its CAN frame (`strider_runtime::protocol::encode_can`); each CAN frame received
//! is decoded (`decode_can`) and handed over as its serial frame. Frames that are not this protocol's —
//! other ids, extended ids, remote frames: another node's traffic on a shared bus — are
//! skipped and counted, as a CAN node's acceptance filter would. An outgoing serial frame that
//! does not decode (a bit the fault injector flipped) is not sent: on a bus, the receivers'
//! CRC check would discard it.

use anyhow::{Context, Result};
use serde_json::json;
use std::io::{Read, Write};
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use strider_runtime::protocol::{
    decode_can, decode_serial, encode_can, encode_serial, CanFrame, MAX_SERIAL_FRAME,
};
use strider_sim::hil::transport::{Inbox, LinkError, Transport};

/// The CAN bit rate when `slcan:PORT` names none, bit/s.
pub const DEFAULT_BITRATE: u32 = 500_000;

/// How often a reader thread blocked on its device looks whether its link was dropped.
const READ_POLL: Duration = Duration::from_millis(50);

/// A CAN link named on the command line: `slcan:PORT[@BITRATE]` or `socketcan:IFACE`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CanSpec {
    /// A Lawicel serial adapter on `port` (e.g. `/dev/ttyACM0`), the bus at `bitrate`.
    Slcan {
        /// Serial device.
        port: String,
        /// CAN bit rate, bit/s (one of [`slcan_bitrate_command`]'s).
        bitrate: u32,
    },
    /// A SocketCAN interface (e.g. `can0`, `vcan0`).
    SocketCan {
        /// Interface name.
        iface: String,
    },
}

impl FromStr for CanSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<CanSpec, String> {
        if let Some(rest) = s.strip_prefix("slcan:") {
            let (port, bitrate) = match rest.rsplit_once('@') {
                Some((port, rate)) => {
                    let rate: u32 = rate
                        .parse()
                        .map_err(|_| format!("`{rate}` is not a bit rate in bit/s"))?;
                    (port, rate)
                }
                None => (rest, DEFAULT_BITRATE),
            };
            if port.is_empty() {
                return Err("slcan: needs a serial port, e.g. slcan:/dev/ttyACM0".into());
            }
            slcan_bitrate_command(bitrate)?;
            Ok(CanSpec::Slcan {
                port: port.to_owned(),
                bitrate,
            })
        } else if let Some(iface) = s.strip_prefix("socketcan:") {
            if iface.is_empty() {
                return Err("socketcan: needs an interface, e.g. socketcan:can0".into());
            }
            Ok(CanSpec::SocketCan {
                iface: iface.to_owned(),
            })
        } else {
            Err(format!(
                "`{s}` is not a CAN link: expected slcan:PORT[@BITRATE] or socketcan:IFACE"
            ))
        }
    }
}

impl std::fmt::Display for CanSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CanSpec::Slcan { port, bitrate } => write!(f, "slcan:{port}@{bitrate}"),
            CanSpec::SocketCan { iface } => write!(f, "socketcan:{iface}"),
        }
    }
}

/// The Lawicel command that sets `bitrate` (`S0`…`S8`), or why there is none.
pub fn slcan_bitrate_command(bitrate: u32) -> Result<&'static str, String> {
    const RATES: [(u32, &str); 9] = [
        (10_000, "S0"),
        (20_000, "S1"),
        (50_000, "S2"),
        (100_000, "S3"),
        (125_000, "S4"),
        (250_000, "S5"),
        (500_000, "S6"),
        (800_000, "S7"),
        (1_000_000, "S8"),
    ];
    RATES
        .iter()
        .find(|r| r.0 == bitrate)
        .map(|r| r.1)
        .ok_or_else(|| {
            let list: Vec<String> = RATES.iter().map(|r| r.0.to_string()).collect();
            format!(
                "slcan adapters take the bit rates {} (bit/s), not {bitrate}",
                list.join(", ")
            )
        })
}

/// A frame as a Lawicel line: `tIIILDD…\r` (id in 3 hex digits, length, data in hex).
pub fn slcan_line(frame: &CanFrame) -> String {
    let mut s = format!("t{:03X}{}", frame.id(), frame.data().len());
    for b in frame.data() {
        s.push_str(&format!("{b:02X}"));
    }
    s.push('\r');
    s
}

/// One thing a CAN device delivered: a line of an slcan stream, or a SocketCAN frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Received {
    /// A standard data frame (`t…`; an adapter's 4-digit timestamp, if any, is dropped).
    Frame(CanFrame),
    /// A frame this protocol does not use: extended (`T`), remote (`r`, `R`), CAN FD.
    Foreign,
    /// A frame line that does not parse.
    Malformed,
    /// Anything else: an adapter's acknowledgement (empty, `z`, `Z`, a bell for an
    /// error), or a peer's set-up command (`O`, `C`, `S6`) on a null-modem link.
    Other,
}

/// Parses one line (without its `\r` or bell terminator).
pub fn parse_slcan_line(line: &[u8]) -> Received {
    match line.first() {
        Some(b't') => parse_standard(line).map_or(Received::Malformed, Received::Frame),
        Some(b'T' | b'r' | b'R' | b'd' | b'D' | b'b' | b'B' | b'x') => Received::Foreign,
        _ => Received::Other,
    }
}

fn parse_standard(line: &[u8]) -> Option<CanFrame> {
    let text = std::str::from_utf8(line).ok()?;
    let id = u16::from_str_radix(text.get(1..4)?, 16).ok()?;
    let len = text.get(4..5)?.parse::<usize>().ok()?;
    let hex = text.get(5..)?;
    // Data, then an optional 4-digit timestamp.
    if len > 8 || (hex.len() != 2 * len && hex.len() != 2 * len + 4) {
        return None;
    }
    let mut data = [0u8; 8];
    for (k, d) in data.iter_mut().enumerate().take(len) {
        *d = u8::from_str_radix(hex.get(2 * k..2 * k + 2)?, 16).ok()?;
    }
    if !hex.get(2 * len..)?.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    CanFrame::new(id, data.get(..len)?)
}

/// Splits an slcan byte stream into lines at `\r` and at the bell (an adapter's error
/// reply). A line longer than any frame's is discarded up to its terminator.
#[derive(Default)]
pub struct SlcanSplitter {
    line: Vec<u8>,
    overlong: bool,
}

/// Longest slcan line this link reads: an extended frame with 8 bytes and a timestamp.
const MAX_SLCAN_LINE: usize = 30;

impl SlcanSplitter {
    /// Feeds bytes; calls `on_line` with each complete line.
    pub fn feed(&mut self, bytes: &[u8], mut on_line: impl FnMut(Received)) {
        for &b in bytes {
            if b == b'\r' || b == 0x07 {
                if self.overlong {
                    on_line(Received::Malformed);
                } else {
                    on_line(parse_slcan_line(&self.line));
                }
                self.line.clear();
                self.overlong = false;
            } else if self.line.len() < MAX_SLCAN_LINE {
                self.line.push(b);
            } else {
                self.overlong = true;
            }
        }
    }
}

/// What a CAN link skipped, shared with its reader thread.
#[derive(Default)]
struct Skipped {
    /// Outgoing serial frames that did not decode (corrupted before the bus) or have no CAN
    /// encoding.
    unsent: AtomicU64,
    /// Received frames that are not this protocol's (other ids, extended, remote).
    foreign: AtomicU64,
    /// Received lines that do not parse (slcan).
    malformed: AtomicU64,
}

/// The bus side of a link: writes one CAN frame; closes the device when the link is dropped.
trait FrameWriter: Send {
    fn write(&mut self, frame: &CanFrame) -> std::io::Result<()>;
    fn close(&mut self) {}
}

/// A CAN link carrying the protocol's frames; see the module's documentation.
pub struct CanLink {
    spec: CanSpec,
    writer: Box<dyn FrameWriter>,
    inbox: Inbox,
    skipped: Arc<Skipped>,
    /// Set when the link is dropped: the reader thread then ends.
    stop: Arc<AtomicBool>,
}

impl CanLink {
    /// Opens the link `spec` names. If nothing arrives for `silence`, `wait` fails with
    /// [`LinkError::Silent`].
    pub fn open(spec: &CanSpec, silence: Duration) -> Result<CanLink> {
        match spec {
            CanSpec::Slcan { port, bitrate } => open_slcan(spec, port, *bitrate, silence),
            CanSpec::SocketCan { iface } => open_socketcan(spec, iface, silence),
        }
    }

    /// A link over a device: `read` blocks for at most [`READ_POLL`] and appends what
    /// arrived (nothing on a timeout); every device shares the translation and the counts.
    fn start(
        spec: &CanSpec,
        silence: Duration,
        mut read: impl FnMut(&mut Vec<Received>) -> std::io::Result<()> + Send + 'static,
        writer: Box<dyn FrameWriter>,
    ) -> CanLink {
        let skipped = Arc::new(Skipped::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (skip, halt) = (skipped.clone(), stop.clone());
        let mut received = Vec::new();
        let inbox = Inbox::spawn(
            move || {
                if halt.load(Ordering::Relaxed) {
                    return Err(std::io::Error::other("the link was closed"));
                }
                received.clear();
                read(&mut received)?;
                let mut out = Vec::new();
                for r in &received {
                    let counter = match r {
                        Received::Frame(f) => {
                            if hand_over(f, &mut out) {
                                continue;
                            }
                            &skip.foreign
                        }
                        Received::Foreign => &skip.foreign,
                        Received::Malformed => &skip.malformed,
                        Received::Other => continue,
                    };
                    counter.fetch_add(1, Ordering::Relaxed);
                }
                Ok(out)
            },
            silence,
        );
        CanLink {
            spec: spec.clone(),
            writer,
            inbox,
            skipped,
            stop,
        }
    }

    /// What the link skipped, as JSON (the `can` key of the reports).
    pub fn report(&self) -> serde_json::Value {
        json!({
            "link": self.spec.to_string(),
            "unsent_frames": self.skipped.unsent.load(Ordering::Relaxed),
            "foreign_frames": self.skipped.foreign.load(Ordering::Relaxed),
            "malformed_lines": self.skipped.malformed.load(Ordering::Relaxed),
        })
    }
}

impl Drop for CanLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.writer.close();
    }
}

impl Transport for CanLink {
    fn now(&self) -> u64 {
        self.inbox.now()
    }

    fn send(&mut self, frame: &[u8]) -> Result<(), LinkError> {
        if let Some(c) = self.inbox.closed() {
            return Err(LinkError::Closed(c.to_owned()));
        }
        let body = frame.strip_suffix(&[0]).unwrap_or(frame);
        let Some(can) = decode_serial(body).ok().and_then(|m| encode_can(&m)) else {
            self.skipped.unsent.fetch_add(1, Ordering::Relaxed);
            return Ok(());
        };
        self.writer.write(&can).map_err(|e| match e.kind() {
            std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::NotConnected => {
                LinkError::Closed(e.to_string())
            }
            _ => LinkError::Io(e),
        })
    }

    fn wait(&mut self, until: u64, rx: &mut Vec<u8>) -> Result<(), LinkError> {
        self.inbox.wait(until, rx)
    }

    fn overflow_bytes(&self) -> u64 {
        self.inbox.overflow_bytes()
    }
}

/// Appends `frame`'s message as a serial frame to `out`; false if it is not one of the
/// protocol's messages.
fn hand_over(frame: &CanFrame, out: &mut Vec<u8>) -> bool {
    let mut buf = [0u8; MAX_SERIAL_FRAME];
    match decode_can(frame).map(|m| encode_serial(&m, &mut buf)) {
        Ok(Ok(n)) => {
            out.extend_from_slice(buf.get(..n).unwrap_or(&[]));
            true
        }
        _ => false,
    }
}

/// An slcan adapter's serial port.
struct SlcanWriter(Box<dyn serialport::SerialPort>);

impl FrameWriter for SlcanWriter {
    fn write(&mut self, frame: &CanFrame) -> std::io::Result<()> {
        self.0.write_all(slcan_line(frame).as_bytes())
    }

    /// Closes the adapter's CAN channel.
    fn close(&mut self) {
        let _ = self.0.write_all(b"C\r");
    }
}

fn open_slcan(spec: &CanSpec, port: &str, bitrate: u32, silence: Duration) -> Result<CanLink> {
    let command = slcan_bitrate_command(bitrate).map_err(anyhow::Error::msg)?;
    // USB adapters ignore the serial line's rate; 115200 suits those on a real UART.
    let mut serial = serialport::new(port, 115_200)
        .timeout(READ_POLL)
        .open()
        .with_context(|| format!("cannot open the slcan adapter on {port}"))?;
    // Close the channel (it may be open from an earlier run), set the rate, open it.
    serial
        .write_all(format!("C\r{command}\rO\r").as_bytes())
        .with_context(|| format!("cannot configure the slcan adapter on {port}"))?;
    let mut reader = serial
        .try_clone()
        .with_context(|| format!("cannot read from {port}"))?;
    let mut splitter = SlcanSplitter::default();
    let mut buf = [0u8; 1024];
    let read = move |received: &mut Vec<Received>| {
        let n = match reader.read(&mut buf) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(()),
            Err(e) => return Err(e),
        };
        splitter.feed(buf.get(..n).unwrap_or(&[]), |line| received.push(line));
        Ok(())
    };
    Ok(CanLink::start(
        spec,
        silence,
        read,
        Box::new(SlcanWriter(serial)),
    ))
}

/// A SocketCAN socket (shared with the reader thread: reads and writes take `&self`).
#[cfg(target_os = "linux")]
struct SocketCanWriter(Arc<socketcan::CanSocket>);

#[cfg(target_os = "linux")]
impl FrameWriter for SocketCanWriter {
    fn write(&mut self, frame: &CanFrame) -> std::io::Result<()> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let id = StandardId::new(frame.id()).ok_or_else(|| std::io::Error::other("bad id"))?;
        let frame = socketcan::CanFrame::new(id, frame.data())
            .ok_or_else(|| std::io::Error::other("bad frame"))?;
        self.0.write_frame(&frame)
    }
}

#[cfg(target_os = "linux")]
fn open_socketcan(spec: &CanSpec, iface: &str, silence: Duration) -> Result<CanLink> {
    use socketcan::{EmbeddedFrame, Socket};
    let socket = socketcan::CanSocket::open(iface)
        .with_context(|| format!("cannot open the SocketCAN interface {iface}"))?;
    socket.set_read_timeout(READ_POLL)?;
    let socket = Arc::new(socket);
    let reader = socket.clone();
    let read = move |received: &mut Vec<Received>| {
        let frame = match reader.read_frame() {
            Ok(f) => f,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return Ok(())
            }
            Err(e) => return Err(e),
        };
        let ours = match (&frame, frame.id()) {
            (socketcan::CanFrame::Data(_), socketcan::Id::Standard(id)) => {
                CanFrame::new(id.as_raw(), frame.data())
            }
            _ => None,
        };
        received.push(ours.map_or(Received::Foreign, Received::Frame));
        Ok(())
    };
    Ok(CanLink::start(
        spec,
        silence,
        read,
        Box::new(SocketCanWriter(socket)),
    ))
}

#[cfg(not(target_os = "linux"))]
fn open_socketcan(_spec: &CanSpec, iface: &str, _silence: Duration) -> Result<CanLink> {
    anyhow::bail!("socketcan:{iface}: SocketCAN exists on Linux only; use an slcan adapter")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print() {
        assert_eq!(
            "slcan:/dev/ttyACM0".parse::<CanSpec>().unwrap(),
            CanSpec::Slcan {
                port: "/dev/ttyACM0".into(),
                bitrate: DEFAULT_BITRATE
            }
        );
        let s: CanSpec = "slcan:/dev/ttyUSB1@1000000".parse().unwrap();
        assert_eq!(s.to_string(), "slcan:/dev/ttyUSB1@1000000");
        let c: CanSpec = "socketcan:vcan0".parse().unwrap();
        assert_eq!(c.to_string(), "socketcan:vcan0");
        for bad in [
            "slcan:",
            "slcan:/dev/x@123",
            "slcan:/dev/x@fast",
            "socketcan:",
            "can0",
        ] {
            let e = bad.parse::<CanSpec>().unwrap_err();
            assert!(!e.is_empty(), "{bad}");
        }
        assert!("slcan:/dev/x@123"
            .parse::<CanSpec>()
            .unwrap_err()
            .contains("500000"));
    }

    #[test]
    fn lines_round_trip_every_protocol_frame() {
        let f = CanFrame::new(0x181, &[1, 0x2A, 0xFF, 0, 9, 8, 7, 6]).unwrap();
        let line = slcan_line(&f);
        assert_eq!(line, "t1818012AFF0009080706\r");
        let body = line.trim_end_matches('\r').as_bytes();
        assert_eq!(parse_slcan_line(body), Received::Frame(f));
        // Lower-case hex and an adapter's timestamp are accepted.
        assert_eq!(
            parse_slcan_line(b"t1818012aff0009080706beef"),
            Received::Frame(f)
        );
        let empty = CanFrame::new(0x080, &[]).unwrap();
        assert_eq!(parse_slcan_line(b"t0800"), Received::Frame(empty));
    }

    #[test]
    fn bad_and_foreign_lines_are_told_apart() {
        for bad in [
            &b"t18"[..],
            b"t1819",
            b"t18120",
            b"t181201",
            b"tXYZ0",
            b"t1812GG00",
            b"t80000",
            b"t080200111",
        ] {
            assert_eq!(
                parse_slcan_line(bad),
                Received::Malformed,
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        for foreign in [&b"T123456782AABB"[..], b"r1234", b"R123456780"] {
            assert_eq!(parse_slcan_line(foreign), Received::Foreign);
        }
        for other in [&b""[..], b"O", b"C", b"S6", b"z", b"V1013"] {
            assert_eq!(parse_slcan_line(other), Received::Other);
        }
    }

    #[test]
    fn the_splitter_cuts_at_cr_and_bell_and_survives_garbage() {
        let mut lines = Vec::new();
        let mut s = SlcanSplitter::default();
        s.feed(b"C\rS6\rO\r\x07t08", |l| lines.push(l));
        s.feed(b"020100\r", |l| lines.push(l));
        let long = vec![b'7'; 200];
        s.feed(&long, |l| lines.push(l));
        s.feed(b"\rt0800\r", |l| lines.push(l));
        assert_eq!(lines.len(), 7, "{lines:?}");
        assert_eq!(
            lines[4],
            Received::Frame(CanFrame::new(0x080, &[1, 0]).unwrap())
        );
        assert_eq!(lines[5], Received::Malformed);
        assert_eq!(
            lines[6],
            Received::Frame(CanFrame::new(0x080, &[]).unwrap())
        );
    }
}
