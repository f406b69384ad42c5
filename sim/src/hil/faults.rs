//! The fault injector: a seeded, deterministic lossy link between the robot and the bus.
//!
//! It sees whole serial frames (one message each) in both directions and, per frame, drops
//! it, flips one bit in it, or holds it back by a fixed delay plus uniform jitter. Delayed
//! frames keep their order (a serial line and a CAN bus do not reorder). The random stream
//! depends only on the seed and the sequence of frames, so an in-process run is repeatable.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// What to inject. All zero = a perfect link.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FaultConfig {
    /// Percentage of frames dropped (0–100).
    pub drop_pct: f64,
    /// Percentage of frames with one bit flipped (0–100).
    pub corrupt_pct: f64,
    /// Extra delay of every frame, µs.
    pub delay_us: u64,
    /// Uniform jitter added to the delay, ±µs (the delay never goes below zero).
    pub jitter_us: u64,
    /// Seed of the injector's random stream.
    pub seed: u64,
}

impl FaultConfig {
    /// Checks the percentages.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("drop", self.drop_pct), ("corrupt", self.corrupt_pct)] {
            if !(0.0..=100.0).contains(&v) {
                return Err(format!("--{name}-pct must be in 0..=100, got {v}"));
            }
        }
        Ok(())
    }

    /// True if the link is perfect.
    pub fn is_clean(&self) -> bool {
        self.drop_pct == 0.0 && self.corrupt_pct == 0.0 && self.delay_us == 0 && self.jitter_us == 0
    }
}

/// What happened to frames, per direction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct FaultCounts {
    /// Frames offered.
    pub frames: u64,
    /// Frames dropped.
    pub dropped: u64,
    /// Frames with a bit flipped.
    pub corrupted: u64,
}

/// The fate of one frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Fate {
    /// Lost.
    Dropped,
    /// Delivered at `due` (µs), possibly corrupted.
    Deliver {
        /// The (possibly corrupted) frame.
        frame: Vec<u8>,
        /// When it arrives.
        due: u64,
        /// Whether a bit was flipped.
        corrupted: bool,
    },
}

/// One direction of the lossy link.
pub struct FaultInjector {
    config: FaultConfig,
    rng: SmallRng,
    last_due: u64,
    counts: FaultCounts,
}

impl FaultInjector {
    /// An injector; `stream` separates the two directions' random streams.
    pub fn new(config: FaultConfig, stream: u64) -> Self {
        let seed = config.seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        FaultInjector {
            config,
            rng: SmallRng::seed_from_u64(seed),
            last_due: 0,
            counts: FaultCounts::default(),
        }
    }

    /// Decides the fate of `frame` (a serial frame with its trailing 0x00) sent at `now`.
    /// A flipped bit never touches the trailing delimiter, so the framing stays in step
    /// unless the flip itself creates a 0x00 (then the decoder sees two broken frames).
    pub fn offer(&mut self, mut frame: Vec<u8>, now: u64) -> Fate {
        self.counts.frames += 1;
        if self.config.is_clean() {
            return Fate::Deliver {
                frame,
                due: now,
                corrupted: false,
            };
        }
        // Draw every random number every time, so one setting does not shift the others.
        let drop = self.rng.random::<f64>() * 100.0 < self.config.drop_pct;
        let corrupt = self.rng.random::<f64>() * 100.0 < self.config.corrupt_pct;
        let body = frame.len().saturating_sub(1).max(1);
        let bit = self.rng.random_range(0..body * 8);
        let jitter = self.rng.random::<f64>() * 2.0 - 1.0;
        if drop {
            self.counts.dropped += 1;
            return Fate::Dropped;
        }
        if corrupt {
            if let Some(b) = frame.get_mut(bit / 8) {
                *b ^= 1 << (bit % 8);
            }
            self.counts.corrupted += 1;
        }
        let delay = self.config.delay_us as f64 + jitter * self.config.jitter_us as f64;
        let due = (now + delay.max(0.0).round() as u64).max(self.last_due);
        self.last_due = due;
        Fate::Deliver {
            frame,
            due,
            corrupted: corrupt,
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> FaultCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_close_and_deterministic() {
        let cfg = FaultConfig {
            drop_pct: 5.0,
            corrupt_pct: 1.0,
            delay_us: 100,
            jitter_us: 50,
            seed: 7,
        };
        let run = || {
            let mut f = FaultInjector::new(cfg, 0);
            let fates: Vec<Fate> = (0..20_000)
                .map(|i| f.offer(vec![1, 2, 3, 4, 0], i * 10))
                .collect();
            (fates, f.counts())
        };
        let (a, ca) = run();
        let (b, _) = run();
        assert_eq!(a, b);
        assert!((800..1200).contains(&ca.dropped), "{ca:?}");
        assert!((130..270).contains(&ca.corrupted), "{ca:?}");
        let mut last = 0;
        for (i, fate) in a.iter().enumerate() {
            if let Fate::Deliver { frame, due, .. } = fate {
                assert_eq!(frame.last(), Some(&0), "the delimiter is never flipped");
                let sent = i as u64 * 10;
                assert!(*due >= sent + 50 && *due <= sent.max(last) + 150);
                assert!(*due >= last, "order kept");
                last = *due;
            }
        }
    }

    #[test]
    fn clean_link_passes_everything_at_once() {
        let mut f = FaultInjector::new(FaultConfig::default(), 1);
        assert_eq!(
            f.offer(vec![9, 0], 5),
            Fate::Deliver {
                frame: vec![9, 0],
                due: 5,
                corrupted: false
            }
        );
    }
}
