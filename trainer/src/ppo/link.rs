//! Link-fault augmentation: one world's bus as the deployed controller will have it, applied
//! to the observations and actions of a rollout (`PpoConfig::link_drop_pct`).
//!
//! Every control step each sensor frame (one per joint, then the three base frames; the
//! slots of `strider_runtime::graph::frame_slots`) is lost with probability `p`; a lost
//! frame's values stay those of the last step that delivered it — the controller's hold.
//! A reading missing for more than `hold_periods + 1` consecutive steps is past the
//! controller's hold window (`sensor_timeout + hold_periods × period`, the timeout 1.5
//! periods): that step's action is zero, the controller's safe state. Each joint's command
//! goes out in `command_repeat` copies, each lost with probability `p`; when every copy is
//! lost the robot applies the joint's previous action.
//! The draws come from the link's own generator, so the policy's noise is the same with the
//! augmentation on or off.

use rand::{Rng, SeedableRng};
use strider_runtime::graph::frame_slots;

/// One world's simulated link.
pub struct LinkSim {
    p: f64,
    max_missing: u32,
    command_repeat: u8,
    joints: usize,
    /// What the controller holds: the observation as last delivered, per frame.
    delivered: Vec<f64>,
    /// Consecutive steps each frame has been missing.
    missing: Vec<u32>,
    /// The action the robot applied last, per joint.
    applied: Vec<f64>,
    /// Whether this step is past the hold window (zero action).
    stopped: bool,
    /// The next observation is delivered whole (an episode's first).
    fresh: bool,
    rng: rand::rngs::SmallRng,
}

impl LinkSim {
    /// A link losing `drop_pct` % of frames for a robot with `joints` hinges, the controller
    /// holding for `hold_periods` and sending `command_repeat` copies of each command; draws
    /// seeded by `seed`.
    pub fn new(
        drop_pct: f64,
        hold_periods: u32,
        command_repeat: u8,
        joints: usize,
        seed: u64,
    ) -> LinkSim {
        LinkSim {
            p: (drop_pct / 100.0).clamp(0.0, 1.0),
            max_missing: hold_periods.saturating_add(1),
            command_repeat: command_repeat.max(1),
            joints,
            delivered: Vec::new(),
            missing: vec![0; joints + 3],
            applied: vec![0.0; joints],
            stopped: false,
            fresh: true,
            rng: rand::rngs::SmallRng::seed_from_u64(seed),
        }
    }

    /// A new episode: its first observation arrives whole, the robot holds no command.
    pub fn reset(&mut self) {
        self.fresh = true;
        self.applied.iter_mut().for_each(|a| *a = 0.0);
    }

    /// The observation the controller sees this step, given the robot's true one.
    pub fn observe(&mut self, truth: &[f64]) -> &[f64] {
        if self.fresh || self.delivered.len() != truth.len() {
            self.delivered = truth.to_vec();
            self.missing.iter_mut().for_each(|m| *m = 0);
            self.fresh = false;
            self.stopped = false;
            return &self.delivered;
        }
        for (frame, missing) in self.missing.iter_mut().enumerate() {
            if self.rng.random_bool(self.p) {
                *missing += 1;
                continue;
            }
            *missing = 0;
            for i in frame_slots(self.joints, frame)
                .into_iter()
                .flatten()
                .flatten()
            {
                if let (Some(d), Some(t)) = (self.delivered.get_mut(i), truth.get(i)) {
                    *d = *t;
                }
            }
        }
        self.stopped = self.missing.iter().any(|&m| m > self.max_missing);
        &self.delivered
    }

    /// The action the robot applies for the policy's `action`: zero past the hold window,
    /// else each joint's, or its previous one where the command was lost.
    pub fn apply(&mut self, action: &[f32]) -> Vec<f64> {
        for (k, a) in self.applied.iter_mut().enumerate() {
            let sent = if self.stopped {
                0.0
            } else {
                action.get(k).copied().unwrap_or(0.0) as f64
            };
            // Every copy is drawn, so the stream does not depend on which copy got through.
            let mut delivered = false;
            for _ in 0..self.command_repeat {
                delivered |= !self.rng.random_bool(self.p);
            }
            if delivered {
                *a = sent;
            }
        }
        self.applied.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_perfect_link_changes_nothing() {
        let mut l = LinkSim::new(0.0, 1, 1, 3, 7);
        for step in 0..50 {
            let truth: Vec<f64> = (0..11).map(|i| (i * step) as f64).collect();
            assert_eq!(l.observe(&truth), &truth[..]);
            assert_eq!(l.apply(&[0.5, -0.5, 0.25]), vec![0.5, -0.5, 0.25]);
        }
    }

    #[test]
    fn lost_frames_hold_whole_frames_and_a_long_loss_stops_the_robot() {
        // Everything lost after the first observation: every value held, commands held,
        // then zero action once past the hold window (hold 1: the third missing step).
        let mut l = LinkSim::new(100.0, 1, 2, 3, 7);
        let first: Vec<f64> = (0..11).map(|i| i as f64).collect();
        assert_eq!(l.observe(&first), &first[..]);
        assert_eq!(
            l.apply(&[0.5, 0.5, 0.5]),
            vec![0.0; 3],
            "the first command is lost too"
        );
        let later = vec![99.0; 11];
        for missing in 1..=4u32 {
            assert_eq!(l.observe(&later), &first[..], "held");
            let stopped = missing > 2;
            assert_eq!(l.stopped, stopped, "missing {missing}");
        }
        l.reset();
        assert_eq!(l.observe(&later), &later[..], "an episode starts whole");
    }

    #[test]
    fn about_p_of_the_frames_are_lost_and_they_are_whole_frames() {
        let mut l = LinkSim::new(10.0, 1, 1, 3, 11);
        let zero = vec![0.0; 11];
        l.observe(&zero);
        let (mut stale, mut n) = (0usize, 0usize);
        for step in 1..=4000 {
            let truth = vec![step as f64; 11];
            let seen = l.observe(&truth).to_vec();
            for frame in 0..6 {
                let slots: Vec<usize> = frame_slots(3, frame)
                    .into_iter()
                    .flatten()
                    .flatten()
                    .collect();
                let held = seen[slots[0]] != truth[slots[0]];
                assert!(slots.iter().all(|&i| (seen[i] != truth[i]) == held));
                stale += held as usize;
                n += 1;
            }
        }
        let rate = stale as f64 / n as f64;
        assert!((rate - 0.1).abs() < 0.01, "{rate}");
    }

    /// With `command_repeat` copies, a command is lost at about `p^copies`.
    #[test]
    fn a_command_is_lost_only_when_every_copy_is() {
        for (copies, want) in [(1u8, 0.3), (2, 0.09), (3, 0.027)] {
            let mut l = LinkSim::new(30.0, 1, copies, 3, 5);
            l.observe(&[0.0; 11]);
            let mut lost = 0usize;
            for step in 1..=20_000 {
                let a = step as f32 * 1e-5;
                lost += l.apply(&[a; 3]).iter().filter(|&&x| x != a as f64).count();
            }
            let rate = lost as f64 / 60_000.0;
            assert!((rate - want).abs() < 0.01, "{copies} copies: {rate}");
        }
    }
}
