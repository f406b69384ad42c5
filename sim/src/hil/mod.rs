//! Hardware in the loop: the simulator as the robot, speaking the runtime's bus protocol.
//!
//! Every control period the robot stand-in sends the task selection, SYNC and the sensor
//! frames of its current state, waits for one command per joint until its deadline, applies
//! them with zero-order hold and steps the physics by one control step. A joint whose
//! command misses the deadline holds its previous command — or the safe action (zero
//! effort) once the controller has reported SafeStop — and the cycle counts as a deadline
//! miss. A command is fresh if it arrived after this cycle's sensors were sent. Before the
//! first cycle the robot waits for the controller's first frame (its boot heartbeat).
//!
//! - [`transport`]: how frames travel (in process on virtual time, or TCP);
//! - [`faults`]: the seeded fault injector (drop, bit flips, delay, jitter);
//! - [`capture`]: the candump log of every frame.
//!
//! On a perfect in-process link with the controller ticking on complete sensor sets, each
//! command is the runtime's forward pass of exactly the observation `strider eval` uses, so
//! the two give bit-identical actions and returns.

pub mod capture;
pub mod faults;
pub mod transport;

use crate::env::Env;
use capture::Capture;
use faults::{Fate, FaultConfig, FaultCounts, FaultInjector};
use std::collections::VecDeque;
use strider_runtime::protocol::{
    encode_serial, Message, NodeState, SerialDecoder, GROUND_ESTIMATE, MAX_SERIAL_FRAME,
};
use transport::{LinkError, Transport};

/// How the robot stand-in runs.
#[derive(Clone, Debug)]
pub struct HilConfig {
    /// Control period, µs (the blob's).
    pub period_us: u64,
    /// Commands must arrive within this long after the sensors were sent, µs.
    pub deadline_us: u64,
    /// Episodes to run.
    pub episodes: usize,
    /// Episode `k` is seeded `seed + k` (as `strider eval`).
    pub seed: u64,
    /// The task's embedding rows in the blob.
    pub robot_id: u16,
    /// The ground's embedding row in the blob.
    pub ground_id: u16,
    /// Faults injected in both directions.
    pub faults: FaultConfig,
    /// Keep every applied action in the report (for comparisons).
    pub record_actions: bool,
    /// How long to wait for the controller's first frame before the first cycle, µs.
    pub startup_timeout_us: u64,
    /// Terrain transitions: `(x_start, ground row)` in increasing `x_start`. When not empty,
    /// the ground selected is that of the last entry with `x_start ≤` the torso's x (the
    /// first entry's below every x), and a TaskSelect goes out as soon as it changes — the
    /// embedding switched at each segment boundary. Empty: always `ground_id`.
    pub ground_schedule: Vec<(f64, u16)>,
    /// How far past a segment boundary the torso is when the embedding switches, metres:
    /// the foot trails the torso onto the new ground (0: at the boundary).
    pub switch_lag_m: f64,
    /// Send no ground label: every TaskSelect names ground `GROUND_ESTIMATE` and the
    /// controller picks the ground with its blob's estimator. `ground_schedule` (or
    /// `ground_id`) is then only the truth its GroundEstimate frames are scored against
    /// ([`HilReport::estimates`]).
    pub estimate_ground: bool,
}

impl HilConfig {
    /// The ground row to select with the torso at `x`.
    pub fn ground_at(&self, x: f64) -> u16 {
        crate::ground::row_at(&self.ground_schedule, x - self.switch_lag_m, self.ground_id)
    }
}

/// One episode's outcome.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeReport {
    /// Undiscounted return.
    pub ret: f64,
    /// Control steps.
    pub length: usize,
    /// Why it ended (`unhealthy`, `physics_blow_up`, `time_limit`).
    pub end: &'static str,
}

/// What a run measured, from the robot's side of the bus.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct HilReport {
    /// Episodes, in order.
    pub episodes: Vec<EpisodeReport>,
    /// Control cycles run.
    pub cycles: u64,
    /// Frames the robot sent (before the injector).
    pub frames_sent: u64,
    /// Frames the robot received and decoded.
    pub frames_received: u64,
    /// Frames the robot's decoder rejected (CRC, COBS, payload).
    pub frames_rejected: u64,
    /// Bytes the link received but dropped because the robot fell behind reading them
    /// (the transport's bounded queue).
    pub rx_overflow_bytes: u64,
    /// Cycles in which some joint's command missed its deadline.
    pub deadline_misses: u64,
    /// Cycles in which the robot applied the safe action to some joint.
    pub safe_cycles: u64,
    /// Entries into SafeStop reported by the controller's status frames.
    pub faults_raised: u64,
    /// Returns to Running reported by the controller's status frames.
    pub recoveries: u64,
    /// The injector, robot → controller.
    pub injected_out: FaultCounts,
    /// The injector, controller → robot.
    pub injected_in: FaultCounts,
    /// Round trip per complete cycle: sensors sent → last command received, µs (the
    /// transport's clock).
    pub round_trip_us: Vec<u64>,
    /// Every applied action, flattened (if asked for).
    pub actions: Vec<f32>,
    /// TaskSelect frames sent because the ground under the robot changed.
    pub task_switches: u64,
    /// With [`HilConfig::estimate_ground`]: how the controller's estimates compared with
    /// the ground under the torso.
    pub estimates: EstimateScore,
}

/// The controller's ground estimates against the ground under the torso, over the cycles
/// of a run: the estimate of a cycle is the last GroundEstimate frame received by the time
/// its commands were applied.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct EstimateScore {
    /// Cycles scored.
    pub cycles: u64,
    /// Cycles whose estimate was the ground under the torso.
    pub correct: u64,
    /// Boundaries the torso crossed (within an episode).
    pub crossings: u64,
    /// Crossings after which the estimate named the new ground before the next crossing
    /// or the episode's end.
    pub resolved: u64,
    /// Cycles from each resolved crossing to the first estimate naming the new ground,
    /// summed (0: the first cycle on the new ground already named it).
    pub delay_cycles: u64,
}

impl EstimateScore {
    /// Share of cycles named right (NaN before any).
    pub fn accuracy(&self) -> f64 {
        self.correct as f64 / self.cycles as f64
    }
    /// Mean cycles from a crossing to the estimate naming the new ground, over the
    /// resolved crossings (NaN without any).
    pub fn mean_delay(&self) -> f64 {
        self.delay_cycles as f64 / self.resolved as f64
    }
}

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum HilError {
    /// The link failed; the report so far is kept.
    #[error("{error} (after {cycles} control cycles)")]
    Link {
        /// What failed.
        error: LinkError,
        /// Cycles completed.
        cycles: u64,
        /// The report up to then.
        report: Box<HilReport>,
    },
    /// The simulator rejected an action (cannot happen with a finite controller).
    #[error("the simulator rejected an action: {0}")]
    Action(crate::env::ActionError),
    /// The capture file failed.
    #[error("capture: {0}")]
    Capture(std::io::Error),
}

/// The robot's end of the bus: the injector in both directions and the decoder.
struct Bus<'t, T: Transport> {
    transport: &'t mut T,
    out: FaultInjector,
    inn: FaultInjector,
    out_queue: VecDeque<(u64, Vec<u8>)>,
    in_queue: VecDeque<(u64, Vec<u8>)>,
    raw: Vec<u8>,
    partial: Vec<u8>,
    decoder: SerialDecoder,
    ready: VecDeque<(u64, Message)>,
    capture: Option<&'t mut Capture>,
    sent: u64,
    received: u64,
    rejected: u64,
}

impl<'t, T: Transport> Bus<'t, T> {
    fn send(&mut self, msg: &Message) -> Result<(), HilError> {
        let now = self.transport.now();
        if let Some(c) = self.capture.as_deref_mut() {
            c.log(now, msg).map_err(HilError::Capture)?;
        }
        let mut buf = [0u8; MAX_SERIAL_FRAME];
        let Ok(n) = encode_serial(msg, &mut buf) else {
            return Ok(());
        };
        self.sent += 1;
        if let Fate::Deliver { frame, due, .. } = self.out.offer(buf[..n].to_vec(), now) {
            self.out_queue.push_back((due, frame));
        }
        self.flush_out()
    }

    fn flush_out(&mut self) -> Result<(), HilError> {
        let now = self.transport.now();
        while self.out_queue.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, frame)) = self.out_queue.pop_front() {
                self.transport
                    .send(&frame)
                    .map_err(|error| self.link_error(error))?;
            }
        }
        Ok(())
    }

    fn link_error(&self, error: LinkError) -> HilError {
        HilError::Link {
            error,
            cycles: 0,
            report: Box::default(),
        }
    }

    /// The next message received, or `None` once the clock reaches `until`.
    fn next(&mut self, until: u64) -> Result<Option<(u64, Message)>, HilError> {
        loop {
            if let Some(m) = self.ready.pop_front() {
                return Ok(Some(m));
            }
            let now = self.transport.now();
            // Deliver inbound frames that are due.
            while self.in_queue.front().is_some_and(|(due, _)| *due <= now) {
                if let Some((_, frame)) = self.in_queue.pop_front() {
                    for b in frame {
                        match self.decoder.feed(b) {
                            Some(Ok(msg)) => {
                                self.received += 1;
                                if let Some(c) = self.capture.as_deref_mut() {
                                    c.log(now, &msg).map_err(HilError::Capture)?;
                                }
                                self.ready.push_back((now, msg));
                            }
                            Some(Err(_)) => self.rejected += 1,
                            None => {}
                        }
                    }
                }
            }
            if !self.ready.is_empty() {
                continue;
            }
            self.flush_out()?;
            if now >= until {
                return Ok(None);
            }
            let mut wake = until;
            for (due, _) in self
                .out_queue
                .front()
                .into_iter()
                .chain(self.in_queue.front())
            {
                wake = wake.min(*due);
            }
            self.transport
                .wait(wake, &mut self.raw)
                .map_err(|error| self.link_error(error))?;
            // Split the byte stream into frames for the injector.
            let at = self.transport.now();
            for b in std::mem::take(&mut self.raw) {
                self.partial.push(b);
                if b == 0 {
                    let frame = std::mem::take(&mut self.partial);
                    if let Fate::Deliver { frame, due, .. } = self.inn.offer(frame, at) {
                        self.in_queue.push_back((due, frame));
                    }
                }
            }
        }
    }
}

/// The sensor frames of the robot's current state: one per joint, then the base.
pub fn sensor_frames(env: &Env) -> Vec<Message> {
    let q = &env.state().qpos;
    let v = &env.state().qvel;
    let joints = q.len().saturating_sub(3);
    let mut out = Vec::with_capacity(joints + 3);
    for k in 0..joints {
        out.push(Message::JointSensor {
            joint: k as u8,
            angle: q[3 + k] as f32,
            velocity: v[3 + k] as f32,
        });
    }
    out.push(Message::BasePose {
        z: q[1] as f32,
        pitch: q[2] as f32,
    });
    out.push(Message::BaseVelocity {
        vx: v[0] as f32,
        vz: v[1] as f32,
    });
    out.push(Message::BaseRate {
        pitch_rate: v[2] as f32,
    });
    out
}

/// Runs `config.episodes` episodes of `env` against the controller behind `transport`.
/// `progress` is called after each episode with its index and outcome.
pub fn run<T: Transport>(
    env: &mut Env,
    transport: &mut T,
    config: &HilConfig,
    capture: Option<&mut Capture>,
    mut progress: impl FnMut(usize, &EpisodeReport),
) -> Result<HilReport, HilError> {
    let joints = env.action_dim();
    let mut bus = Bus {
        transport,
        out: FaultInjector::new(config.faults, 1),
        inn: FaultInjector::new(config.faults, 2),
        out_queue: VecDeque::new(),
        in_queue: VecDeque::new(),
        raw: Vec::new(),
        partial: Vec::new(),
        decoder: SerialDecoder::new(),
        ready: VecDeque::new(),
        capture,
        sent: 0,
        received: 0,
        rejected: 0,
    };
    let mut report = HilReport::default();
    let result = cycles(env, &mut bus, config, joints, &mut report, &mut progress);
    report.frames_sent = bus.sent;
    report.frames_received = bus.received;
    report.frames_rejected = bus.rejected;
    report.rx_overflow_bytes = bus.transport.overflow_bytes();
    report.injected_out = bus.out.counts();
    report.injected_in = bus.inn.counts();
    match result {
        Ok(()) => Ok(report),
        Err(HilError::Link { error, .. }) => Err(HilError::Link {
            error,
            cycles: report.cycles,
            report: Box::new(report),
        }),
        Err(e) => Err(e),
    }
}

fn cycles<T: Transport>(
    env: &mut Env,
    bus: &mut Bus<'_, T>,
    config: &HilConfig,
    joints: usize,
    report: &mut HilReport,
    progress: &mut impl FnMut(usize, &EpisodeReport),
) -> Result<(), HilError> {
    let mut held = Applied::new(joints);
    let mut controller_safe = false;
    // Boot-up: wait for the controller's first frame (its heartbeat), as a CANopen master
    // waits for a node's boot-up message, so the first cycle is not lost to connecting.
    let boot_deadline = bus.transport.now() + config.startup_timeout_us;
    match bus.next(boot_deadline)? {
        Some((_, msg)) => track(&msg, &mut held, &mut controller_safe, report, None),
        None => {
            return Err(HilError::Link {
                error: LinkError::Silent(std::time::Duration::from_micros(
                    config.startup_timeout_us,
                )),
                cycles: 0,
                report: Box::default(),
            })
        }
    }
    let start = bus.transport.now();
    let mut cycle: u64 = 0;
    let mut selected: Option<u16> = None;
    for episode in 0..config.episodes {
        env.seed(config.seed + episode as u64);
        env.reset();
        let mut ret = 0.0;
        // The ground under the torso, and cycles since it changed while no estimate named it.
        let mut truth_before: Option<u16> = None;
        let mut pending: Option<u64> = None;
        loop {
            let t_k = start + cycle * config.period_us;
            // Until this cycle starts: late frames, status, heartbeats.
            while let Some((_, msg)) = bus.next(t_k)? {
                track(&msg, &mut held, &mut controller_safe, report, None);
            }
            // The task at every episode start, every 25 cycles (it is idempotent, so a lost
            // one costs at most 200 ms of a wrong or missing task), and when the ground under
            // the robot changes.
            let x = env.state().qpos[0];
            let truth = crate::ground::row_at(&config.ground_schedule, x, config.ground_id);
            let ground = if config.estimate_ground {
                GROUND_ESTIMATE
            } else {
                config.ground_at(x)
            };
            let switched = env.steps() > 0 && Some(ground) != selected;
            if cycle % 25 == 0 || env.steps() == 0 || switched {
                bus.send(&Message::TaskSelect {
                    robot: config.robot_id,
                    ground,
                })?;
                report.task_switches += u64::from(switched);
                selected = Some(ground);
            }
            bus.send(&Message::Sync {
                cycle: cycle as u16,
            })?;
            for msg in sensor_frames(env) {
                bus.send(&msg)?;
            }
            let sent_at = bus.transport.now();
            let mut fresh = vec![false; joints];
            let deadline = sent_at + config.deadline_us;
            while !fresh.iter().all(|&f| f) {
                let Some((at, msg)) = bus.next(deadline)? else {
                    break;
                };
                track(
                    &msg,
                    &mut held,
                    &mut controller_safe,
                    report,
                    Some(&mut fresh),
                );
                if fresh.iter().all(|&f| f) {
                    report.round_trip_us.push(at - sent_at);
                }
            }
            let mut safe = false;
            for (h, f) in held.effort.iter_mut().zip(&fresh) {
                if !f && controller_safe {
                    *h = 0.0;
                    safe = true;
                }
            }
            if config.estimate_ground {
                score_estimate(
                    &mut report.estimates,
                    held.estimate,
                    truth,
                    &mut truth_before,
                    &mut pending,
                );
            }
            report.deadline_misses += u64::from(!fresh.iter().all(|&f| f));
            report.safe_cycles += u64::from(safe);
            if config.record_actions {
                report.actions.extend_from_slice(&held.effort);
            }
            let action: Vec<f64> = held.effort.iter().map(|&a| a as f64).collect();
            let info = env.step(&action).map_err(HilError::Action)?;
            ret += info.reward;
            cycle += 1;
            report.cycles = cycle;
            if let Some(end) = info.end {
                let e = EpisodeReport {
                    ret,
                    length: env.steps(),
                    end: end.as_str(),
                };
                progress(episode, &e);
                report.episodes.push(e);
                break;
            }
        }
    }
    Ok(())
}

/// Scores one cycle's estimate against the ground under the torso: `truth_before` is the
/// previous cycle's ground of this episode, `pending` the cycles since a crossing that no
/// estimate has resolved yet.
fn score_estimate(
    score: &mut EstimateScore,
    estimate: Option<u16>,
    truth: u16,
    truth_before: &mut Option<u16>,
    pending: &mut Option<u64>,
) {
    score.cycles += 1;
    score.correct += u64::from(estimate == Some(truth));
    if truth_before.is_some_and(|t| t != truth) {
        score.crossings += 1;
        *pending = Some(0);
    }
    *truth_before = Some(truth);
    if let Some(waited) = *pending {
        if estimate == Some(truth) {
            score.resolved += 1;
            score.delay_cycles += waited;
            *pending = None;
        } else {
            *pending = Some(waited + 1);
        }
    }
}

/// What the robot applies: per joint the effort of the last command and the controller
/// cycle it came from; and the controller's last ground estimate.
struct Applied {
    effort: Vec<f32>,
    cycle: Vec<Option<u16>>,
    estimate: Option<u16>,
}

impl Applied {
    fn new(joints: usize) -> Self {
        Applied {
            effort: vec![0.0; joints],
            cycle: vec![None; joints],
            estimate: None,
        }
    }
}

/// Applies one received message to the robot's view: commands update the held action
/// (and mark the joint fresh during a cycle's wait), status frames the controller's state.
/// A command from the cycle already applied is a copy (the controller may send each
/// command more than once) and is ignored: a late copy must not pass for the next
/// cycle's command.
fn track(
    msg: &Message,
    held: &mut Applied,
    controller_safe: &mut bool,
    report: &mut HilReport,
    fresh: Option<&mut Vec<bool>>,
) {
    match *msg {
        Message::Command {
            joint,
            effort,
            cycle,
        } => {
            // A non-finite or out-of-range effort is the controller's bug; clamp it.
            let effort = if effort.is_finite() {
                effort.clamp(-1.0, 1.0)
            } else {
                0.0
            };
            let j = joint as usize;
            if let (Some(h), Some(c)) = (held.effort.get_mut(j), held.cycle.get_mut(j)) {
                if *c == Some(cycle) {
                    return;
                }
                *h = effort;
                *c = Some(cycle);
                if let Some(f) = fresh.and_then(|f| f.get_mut(joint as usize)) {
                    *f = true;
                }
            }
        }
        Message::Status { state, .. } => {
            let safe = state == NodeState::SafeStop;
            if safe && !*controller_safe {
                report.faults_raised += 1;
            }
            if !safe
                && *controller_safe
                && matches!(state, NodeState::Running | NodeState::Degraded)
            {
                report.recoveries += 1;
            }
            *controller_safe = safe;
        }
        Message::GroundEstimate { ground, .. } => held.estimate = Some(ground),
        // Heartbeats repeat the state, so a lost status frame is corrected within 100 ms.
        Message::Heartbeat { state, .. } if state != NodeState::Ready => {
            *controller_safe = state == NodeState::SafeStop;
        }
        _ => {}
    }
}

/// p50, p99 and max of `values` (0 for an empty list).
pub fn percentiles(values: &[u64]) -> (u64, u64, u64) {
    if values.is_empty() {
        return (0, 0, 0);
    }
    let mut v = values.to_vec();
    v.sort_unstable();
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99), v[v.len() - 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ground_at_follows_the_schedule() {
        let mut c = HilConfig {
            period_us: 8000,
            deadline_us: 6000,
            episodes: 1,
            seed: 0,
            robot_id: 0,
            ground_id: 7,
            faults: FaultConfig::default(),
            record_actions: false,
            startup_timeout_us: 1,
            ground_schedule: Vec::new(),
            switch_lag_m: 0.0,
            estimate_ground: false,
        };
        assert_eq!(c.ground_at(100.0), 7, "no schedule: the fixed ground");
        c.ground_schedule = vec![(f64::NEG_INFINITY, 0), (2.0, 3), (4.0, 1)];
        assert_eq!(c.ground_at(-5.0), 0);
        assert_eq!(c.ground_at(1.99), 0);
        assert_eq!(c.ground_at(2.0), 3);
        assert_eq!(c.ground_at(3.5), 3);
        assert_eq!(c.ground_at(40.0), 1);
        c.switch_lag_m = 0.5;
        assert_eq!(c.ground_at(2.49), 0, "the switch waits for the lag");
        assert_eq!(c.ground_at(2.5), 3);
    }

    /// A copy of a command already applied (same joint, same cycle) neither changes the
    /// effort nor counts as this cycle's command; the next cycle's does.
    #[test]
    fn a_late_copy_does_not_pass_for_the_next_command() {
        let mut applied = Applied::new(2);
        let mut safe = false;
        let mut report = HilReport::default();
        let cmd = |joint: u8, effort: f32, cycle: u16| Message::Command {
            joint,
            effort,
            cycle,
        };
        let mut fresh = vec![false; 2];
        track(
            &cmd(0, 0.5, 7),
            &mut applied,
            &mut safe,
            &mut report,
            Some(&mut fresh),
        );
        assert_eq!((applied.effort[0], fresh[0]), (0.5, true));
        // The next cycle's wait: the late copy of cycle 7 arrives first.
        let mut fresh = vec![false; 2];
        track(
            &cmd(0, 0.5, 7),
            &mut applied,
            &mut safe,
            &mut report,
            Some(&mut fresh),
        );
        assert!(!fresh[0], "a copy is not the next command");
        track(
            &cmd(0, -0.25, 8),
            &mut applied,
            &mut safe,
            &mut report,
            Some(&mut fresh),
        );
        assert_eq!((applied.effort[0], fresh[0]), (-0.25, true));
        // Another joint's command of the same cycle is its own.
        track(
            &cmd(1, 0.75, 8),
            &mut applied,
            &mut safe,
            &mut report,
            Some(&mut fresh),
        );
        assert_eq!((applied.effort[1], fresh[1]), (0.75, true));
    }

    #[test]
    fn percentiles_of_a_list() {
        assert_eq!(percentiles(&[]), (0, 0, 0));
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentiles(&v), (51, 99, 100));
    }
}
