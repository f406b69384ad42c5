//! The capture writer: every message on the bus, in its CAN encoding, as a candump log
//! line `(seconds.micros) can0 ID#DATA` (the format of can-utils' `candump -l`), so
//! `canplayer`, `log2asc` and users' scripts read it. Times are the run's clock: virtual
//! for `inproc`, wall time since the start for the others.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use strider_runtime::protocol::{encode_can, Message};

/// Writes a candump log to a temporary file and renames it into place on `finish`.
pub struct Capture {
    out: BufWriter<std::fs::File>,
    tmp: PathBuf,
    path: PathBuf,
    lines: u64,
}

impl Capture {
    /// Starts a capture to `path`.
    pub fn create(path: &Path) -> std::io::Result<Capture> {
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        let file = std::fs::File::create(&tmp)?;
        Ok(Capture {
            out: BufWriter::new(file),
            tmp,
            path: path.to_owned(),
            lines: 0,
        })
    }

    /// Logs `msg` seen on the bus at `t_us`.
    pub fn log(&mut self, t_us: u64, msg: &Message) -> std::io::Result<()> {
        let Some(frame) = encode_can(msg) else {
            return Ok(());
        };
        self.lines += 1;
        writeln!(self.out, "{}", candump_line(t_us, frame.id(), frame.data()))
    }

    /// Lines written.
    pub fn lines(&self) -> u64 {
        self.lines
    }

    /// Flushes and moves the log into place.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.flush()?;
        self.out.get_ref().sync_all()?;
        std::fs::rename(&self.tmp, &self.path)
    }
}

/// One candump log line.
pub fn candump_line(t_us: u64, id: u16, data: &[u8]) -> String {
    let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
    format!(
        "({}.{:06}) can0 {:03X}#{}",
        t_us / 1_000_000,
        t_us % 1_000_000,
        id,
        hex
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_format() {
        assert_eq!(
            candump_line(1_234_567, 0x190, &[0xDE, 0xAD, 0xBE, 0xEF]),
            "(1.234567) can0 190#DEADBEEF"
        );
        assert_eq!(candump_line(5, 0x80, &[]), "(0.000005) can0 080#");
    }
}
