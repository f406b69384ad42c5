//! Transports: how serial frames travel between the robot stand-in and the controller,
//! after smoltcp's `phy` — one small interface ([`Transport`]), a few wrappers.
//!
//! Every transport carries the serial framing of `runtime/PROTOCOL.md` (one message per
//! COBS frame, CRC-32), so a flipped bit is caught whatever the link. The clock belongs to
//! the transport: [`Inproc`] runs the controller in this process on virtual time (lock-step,
//! fully deterministic); [`Tcp`] is a byte stream to another process (a `strider
//! controller`, or QEMU's serial port) on the wall clock.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use strider_runtime::controller::{Controller, Counters};
use strider_runtime::protocol::{encode_serial, SerialDecoder, MAX_SERIAL_FRAME};

/// A link failure.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The other side closed the connection or went away.
    #[error("the other side closed the link: {0}")]
    Closed(String),
    /// Nothing arrived from the other side for too long.
    #[error("the other side has been silent for {0:?}")]
    Silent(Duration),
    /// Another I/O error (in the message, so not also the error's source: printed once).
    #[error("link I/O error: {0}")]
    Io(std::io::Error),
}

impl From<std::io::Error> for LinkError {
    fn from(e: std::io::Error) -> Self {
        LinkError::Io(e)
    }
}

/// One byte/frame interface: send a frame, wait for bytes, tell the time.
pub trait Transport {
    /// The transport's clock, µs.
    fn now(&self) -> u64;
    /// Writes one serial frame (with its trailing 0x00).
    fn send(&mut self, frame: &[u8]) -> Result<(), LinkError>;
    /// Waits until the clock reaches `until` or bytes arrive, whichever is first, and
    /// appends what arrived to `rx`.
    fn wait(&mut self, until: u64, rx: &mut Vec<u8>) -> Result<(), LinkError>;
    /// Bytes received but dropped because the consumer fell behind (bounded queues).
    fn overflow_bytes(&self) -> u64 {
        0
    }
}

/// The controller in this process, on virtual time: a frame sent at `t` is decoded and
/// handed to the controller at `t`; the controller's output is available at once. Time
/// advances only in [`Transport::wait`], through the controller's own deadlines.
pub struct Inproc<'a> {
    controller: Controller<'a>,
    decoder: SerialDecoder,
    clock: u64,
    pending: Vec<u8>,
    tick_ns: Vec<u64>,
}

impl<'a> Inproc<'a> {
    /// Wraps `controller`; the clock starts at 0.
    pub fn new(controller: Controller<'a>) -> Self {
        Inproc {
            controller,
            decoder: SerialDecoder::new(),
            clock: 0,
            pending: Vec::new(),
            tick_ns: Vec::new(),
        }
    }

    /// The controller's counters.
    pub fn counters(&self) -> Counters {
        self.controller.counters()
    }

    /// Host wall time of each controller poll that ran a tick, ns.
    pub fn tick_ns(&self) -> &[u64] {
        &self.tick_ns
    }

    fn drain(&mut self) {
        loop {
            let ticks = self.controller.counters().ticks;
            let t0 = Instant::now();
            let Some(msg) = self.controller.poll(self.clock) else {
                break;
            };
            if self.controller.counters().ticks != ticks {
                self.tick_ns.push(t0.elapsed().as_nanos() as u64);
            }
            let mut buf = [0u8; MAX_SERIAL_FRAME];
            if let Ok(n) = encode_serial(&msg, &mut buf) {
                self.pending.extend_from_slice(&buf[..n]);
            }
        }
    }
}

impl Transport for Inproc<'_> {
    fn now(&self) -> u64 {
        self.clock
    }

    fn send(&mut self, frame: &[u8]) -> Result<(), LinkError> {
        for &b in frame {
            match self.decoder.feed(b) {
                Some(Ok(msg)) => self.controller.on_message(msg, self.clock),
                Some(Err(_)) => self.controller.on_rejected_frame(),
                None => {}
            }
        }
        self.drain();
        Ok(())
    }

    fn wait(&mut self, until: u64, rx: &mut Vec<u8>) -> Result<(), LinkError> {
        loop {
            if !self.pending.is_empty() {
                rx.append(&mut self.pending);
                return Ok(());
            }
            if self.clock >= until {
                return Ok(());
            }
            self.clock = self.controller.poll_at().clamp(self.clock, until);
            self.drain();
        }
    }
}

/// Bytes the reader thread may hold for the consumer: over a second of a 125 Hz bus's
/// traffic. Past that a peer is flooding; what overflows is dropped and counted
/// ([`Inbox::overflow_bytes`]), so that memory stays bounded. The budget is in bytes, not
/// chunks: a serial port emulated byte by byte delivers one-byte chunks, and a consumer
/// descheduled for a few milliseconds must not lose them.
pub const RX_QUEUE_BYTES: u64 = 256 * 1024;

/// What a chunk costs of [`RX_QUEUE_BYTES`] at least (its allocation's bookkeeping), so
/// that a stream of tiny chunks stays bounded too.
const MIN_CHUNK_COST: u64 = 64;

fn chunk_cost(chunk: &[u8]) -> u64 {
    (chunk.len() as u64).max(MIN_CHUNK_COST)
}

/// What a wall-clock link received: a reader thread blocks on the device and hands chunks of
/// serial-framed bytes over a channel bounded by [`RX_QUEUE_BYTES`], so waiting is
/// `recv_timeout` on a futex (microsecond wake-ups) — a device read timeout would round up
/// to the kernel's tick (4 ms), a whole half period. Shared by [`Tcp`] and the CAN links.
pub struct Inbox {
    start: Instant,
    silence: Duration,
    last_rx: Instant,
    rx: Receiver<std::io::Result<Vec<u8>>>,
    closed: Option<String>,
    queued: Arc<AtomicU64>,
    overflow: Arc<AtomicU64>,
}

impl Inbox {
    /// Starts the reader thread: `read` blocks until it has bytes (an empty chunk is
    /// skipped) and returns an error at the end of the stream, which ends the thread. If
    /// nothing arrives for `silence`, [`Inbox::wait`] fails with [`LinkError::Silent`] — a
    /// hung peer never hangs this side. The clock starts now.
    pub fn spawn(
        mut read: impl FnMut() -> std::io::Result<Vec<u8>> + Send + 'static,
        silence: Duration,
    ) -> Inbox {
        let (tx, rx) = channel();
        let queued = Arc::new(AtomicU64::new(0));
        let overflow = Arc::new(AtomicU64::new(0));
        let (held, dropped) = (queued.clone(), overflow.clone());
        std::thread::spawn(move || loop {
            let r = match read() {
                Ok(chunk) if chunk.is_empty() => continue,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                r => r,
            };
            let end = r.is_err();
            if let Ok(chunk) = &r {
                // The only producer: the check and the add cannot race another add.
                let cost = chunk_cost(chunk);
                if held.load(Ordering::Acquire) + cost > RX_QUEUE_BYTES {
                    dropped.fetch_add(chunk.len() as u64, Ordering::Relaxed);
                    continue;
                }
                held.fetch_add(cost, Ordering::AcqRel);
            }
            // The end of the stream is always queued: it must not be lost.
            if tx.send(r).is_err() || end {
                return;
            }
        });
        Inbox {
            start: Instant::now(),
            silence,
            last_rx: Instant::now(),
            rx,
            closed: None,
            queued,
            overflow,
        }
    }

    /// µs since the inbox was made.
    pub fn now(&self) -> u64 {
        self.start.elapsed().as_micros() as u64
    }

    /// Why the stream ended, once it has.
    pub fn closed(&self) -> Option<&str> {
        self.closed.as_deref()
    }

    /// Bytes received but dropped because the consumer fell [`RX_QUEUE_BYTES`] behind.
    pub fn overflow_bytes(&self) -> u64 {
        self.overflow.load(Ordering::Relaxed)
    }

    /// [`Transport::wait`] on this inbox's clock.
    pub fn wait(&mut self, until: u64, rx: &mut Vec<u8>) -> Result<(), LinkError> {
        if let Some(c) = &self.closed {
            return Err(LinkError::Closed(c.clone()));
        }
        let now = self.now();
        if now >= until {
            return Ok(());
        }
        if self.last_rx.elapsed() > self.silence {
            return Err(LinkError::Silent(self.silence));
        }
        match self.rx.recv_timeout(Duration::from_micros(until - now)) {
            Ok(Ok(bytes)) => {
                self.queued.fetch_sub(chunk_cost(&bytes), Ordering::AcqRel);
                self.last_rx = Instant::now();
                rx.extend_from_slice(&bytes);
                Ok(())
            }
            Ok(Err(e)) => {
                let why = e.to_string();
                self.closed = Some(why.clone());
                Err(LinkError::Closed(why))
            }
            Err(RecvTimeoutError::Timeout) => Ok(()),
            Err(RecvTimeoutError::Disconnected) => {
                self.closed = Some("reader ended".into());
                Err(LinkError::Closed("reader ended".into()))
            }
        }
    }
}

/// A TCP byte stream on the wall clock (time 0 = when it was made), its reads in an
/// [`Inbox`].
pub struct Tcp {
    stream: TcpStream,
    inbox: Inbox,
}

impl Tcp {
    /// Wraps a connected stream. If nothing arrives for `silence`, `wait` fails with
    /// [`LinkError::Silent`].
    pub fn new(stream: TcpStream, silence: Duration) -> std::io::Result<Tcp> {
        stream.set_nodelay(true)?;
        stream.set_read_timeout(None)?;
        let mut reader = stream.try_clone()?;
        let mut buf = vec![0u8; 4096];
        let inbox = Inbox::spawn(
            move || match reader.read(&mut buf) {
                Ok(0) => Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "end of stream",
                )),
                Ok(n) => Ok(buf[..n].to_vec()),
                Err(e) => Err(e),
            },
            silence,
        );
        Ok(Tcp { stream, inbox })
    }
}

impl Drop for Tcp {
    fn drop(&mut self) {
        // Wakes the reader thread, which then ends.
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

impl Transport for Tcp {
    fn now(&self) -> u64 {
        self.inbox.now()
    }

    fn send(&mut self, frame: &[u8]) -> Result<(), LinkError> {
        if let Some(c) = self.inbox.closed() {
            return Err(LinkError::Closed(c.to_owned()));
        }
        self.stream.write_all(frame).map_err(|e| match e.kind() {
            std::io::ErrorKind::BrokenPipe
            | std::io::ErrorKind::ConnectionReset
            | std::io::ErrorKind::ConnectionAborted => LinkError::Closed(e.to_string()),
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc::sync_channel;

    /// An inbox fed `chunks` one-byte chunks by its reader thread, then the end of the
    /// stream; returns every byte the consumer got once the reader has finished.
    fn drain_after(chunks: usize, chunk_len: usize) -> (Vec<u8>, u64) {
        let (done_tx, done_rx) = sync_channel(1);
        let mut sent = 0;
        let mut inbox = Inbox::spawn(
            move || {
                if sent == chunks {
                    let _ = done_tx.send(());
                    return Err(std::io::ErrorKind::UnexpectedEof.into());
                }
                sent += 1;
                Ok(vec![(sent % 251) as u8 + 1; chunk_len])
            },
            Duration::from_secs(60),
        );
        // The consumer reads nothing until the producer is done, as a descheduled robot.
        done_rx.recv().expect("reader finished");
        let mut got = Vec::new();
        while inbox.wait(u64::MAX, &mut got).is_ok() {}
        (got, inbox.overflow_bytes())
    }

    #[test]
    fn a_consumer_behind_by_many_one_byte_chunks_loses_none() {
        // 2,000 one-byte chunks: 160 command frames' worth, far past the old 64-chunk queue.
        let (got, dropped) = drain_after(2000, 1);
        assert_eq!(dropped, 0);
        assert_eq!(got.len(), 2000);
        assert!(got
            .iter()
            .enumerate()
            .all(|(k, &b)| b == ((k + 1) % 251) as u8 + 1));
    }

    #[test]
    fn a_flood_past_the_byte_budget_is_dropped_and_counted() {
        let chunk = 4096;
        let chunks = 2 * RX_QUEUE_BYTES as usize / chunk;
        let (got, dropped) = drain_after(chunks, chunk);
        assert_eq!(
            got.len() as u64,
            RX_QUEUE_BYTES,
            "the budget is filled exactly"
        );
        assert_eq!(got.len() as u64 + dropped, (chunks * chunk) as u64);
    }
}
