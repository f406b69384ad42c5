//! The controller: a sans-IO state machine fed messages and timestamps from outside (after
//! smoltcp's interface), which runs the policy at the blob's fixed control period.
//!
//! `on_message(msg, now)` records sensors and task selection; `poll(now)` runs any control
//! tick that is due and hands out the messages to send, one per call. Time is microseconds
//! from any origin, passed in — never read inside. At each tick, with a selected task and a
//! complete, fresh and plausible sensor set, the controller assembles the observation
//! ([`crate::graph::assemble_observation`]), runs [`crate::model::forward`] and emits one
//! command per joint (in [`ControllerConfig::command_repeat`] copies). A sensor missing from the set (not updated since the previous tick: a
//! lost frame) is held — its last reading used — for up to `hold_periods` periods past the
//! sensor timeout; the controller then reports [`NodeState::Degraded`] with the held
//! sources. Past that, or on any other failure, it enters its safe state: zero effort (or
//! damping against the last valid joint velocity, if configured) and a status frame with the
//! reason; it recovers on the first good tick.
//!
//! When a tick runs is the [`TickMode`]: on a free-running fixed-period clock
//! ([`TickMode::Timer`]; ticks missed entirely are counted as overruns and skipped, as
//! ros2_control does, never run late in a burst), or as soon as a complete sensor set has
//! arrived ([`TickMode::SensorSet`], as a CANopen node acts on its synchronous PDOs), which
//! keeps the observation-to-action latency at the compute time instead of up to a period.

use crate::blob::{Policy, ANY_ROW, MAX_ACTIONS, MAX_OBS};
use crate::estimator::GroundWindow;
use crate::graph::{advance_frame, assemble_observation};
use crate::model::{forward, forward_blended, GroundRow, Workspace};
use crate::protocol::{FaultCode, Message, NodeState, GROUND_ESTIMATE};

/// When the controller ticks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TickMode {
    /// Every control period on the caller's clock, whatever has arrived.
    Timer,
    /// As soon as every sensor has been updated since the previous tick. If the set is
    /// incomplete `set_wait_us` after its first frame (a frame was lost), the tick runs
    /// then with the held older readings; if nothing arrives at all, a tick runs half a
    /// period past the sensor timeout after the last one (2 periods by default), then every
    /// period — on held readings while they last, then stale ones: the safe state.
    SensorSet,
}

/// Tunables of the controller.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerConfig {
    /// When ticks run. Default: [`TickMode::Timer`].
    pub tick: TickMode,
    /// [`TickMode::SensorSet`]: how long after a set's first frame an incomplete set is
    /// given up on (µs). Must exceed the time the link takes to carry a whole set.
    /// Default: a quarter period.
    pub set_wait_us: u64,
    /// A sensor value older than this (µs) is stale. Default: 1.5 control periods (as
    /// CANopen's SYNC timeout).
    pub sensor_timeout_us: u64,
    /// How many periods past `sensor_timeout_us` a missing sensor's last reading may still
    /// be used (state [`NodeState::Degraded`]) before the safe state. 0: a missing reading
    /// is used only while it is within the sensor timeout. Default:
    /// [`DEFAULT_HOLD_PERIODS`].
    pub hold_periods: u32,
    /// Whether a held joint angle, torso height and pitch are extrapolated by their last
    /// rates to the time of the rest of the set ([`crate::graph::advance_frame`]) instead of
    /// used as they are. Default: [`DEFAULT_EXTRAPOLATE_HELD`].
    pub extrapolate_held: bool,
    /// Copies of each command frame sent per tick (1 to [`MAX_COMMAND_REPEAT`]; copies
    /// carry the same effort and `cycle`, and a robot applies the first it receives of a
    /// cycle and skips the rest). On a link that loses frames independently a second copy
    /// turns a loss rate `p` into `p²`, at the cost of one more frame per joint per period.
    /// Default: [`DEFAULT_COMMAND_REPEAT`].
    pub command_repeat: u8,
    /// Safe-state damping: effort = −damping × joint velocity (clamped to ±1); 0 = zero torque.
    pub safe_damping: f32,
    /// |joint angle| above this (rad) is implausible.
    pub max_angle: f32,
    /// |velocity| above this (rad/s or m/s) is implausible.
    pub max_velocity: f32,
    /// |torso height| above this (m) is implausible.
    pub max_height: f32,
    /// Heartbeat period (µs); 0 = no heartbeats.
    pub heartbeat_us: u64,
    /// This node's id in heartbeats.
    pub node_id: u8,
    /// Control cycles over which a change of ground row (a TaskSelect naming another
    /// ground, or the estimator naming one) is eased in: the policy reads
    /// `w × e_old + (1 − w) × e_new` with `w` = K/(K+1), …, 1/(K+1), then the new row alone.
    /// 0: the new row at once. A change during a blend starts a new one from the row the
    /// blend was heading to. The controller knows no episodes: a robot reset onto another
    /// ground eases in the same way. Default: [`DEFAULT_GROUND_BLEND_CYCLES`].
    pub ground_blend_cycles: u16,
}

impl ControllerConfig {
    /// Defaults for a control period of `period_us`.
    pub fn for_period(period_us: u32) -> Self {
        ControllerConfig {
            tick: TickMode::Timer,
            set_wait_us: period_us as u64 / 4,
            sensor_timeout_us: (period_us as u64 * 3).div_ceil(2),
            hold_periods: DEFAULT_HOLD_PERIODS,
            extrapolate_held: DEFAULT_EXTRAPOLATE_HELD,
            command_repeat: DEFAULT_COMMAND_REPEAT,
            safe_damping: 0.0,
            max_angle: 10.0,
            max_velocity: 100.0,
            max_height: 10.0,
            heartbeat_us: 100_000,
            node_id: 1,
            ground_blend_cycles: DEFAULT_GROUND_BLEND_CYCLES,
        }
    }
}

/// Periods past the sensor timeout a missing reading is held by default (see
/// [`ControllerConfig::hold_periods`]; chosen by the lossy-link measurement in
/// `docs/results/robustness/`).
pub const DEFAULT_HOLD_PERIODS: u32 = 1;

/// Whether held readings are extrapolated by default (see
/// [`ControllerConfig::extrapolate_held`]; off: the lossy-link measurement in
/// `docs/results/robustness/` found no gain from it).
pub const DEFAULT_EXTRAPOLATE_HELD: bool = false;

/// Copies of each command frame by default (see [`ControllerConfig::command_repeat`];
/// chosen by the lossy-link measurement in `docs/results/robustness/`).
pub const DEFAULT_COMMAND_REPEAT: u8 = 2;

/// Cycles a change of ground row is eased over by default (see
/// [`ControllerConfig::ground_blend_cycles`]).
pub const DEFAULT_GROUND_BLEND_CYCLES: u16 = 0;

/// Most copies of each command frame per tick (the outbox holds them all).
pub const MAX_COMMAND_REPEAT: u8 = 3;

/// The outbox: a tick's commands with their copies, a status frame and a heartbeat.
const OUTBOX: usize = MAX_ACTIONS * MAX_COMMAND_REPEAT as usize + 5;

/// Counters, for status reports and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Control ticks run.
    pub ticks: u32,
    /// Ticks missed entirely (skipped).
    pub overruns: u32,
    /// Ticks that found a stale sensor.
    pub stale: u32,
    /// Frames the caller reported as rejected (bad CRC, unknown id, …).
    pub rejected_frames: u32,
    /// Messages accepted.
    pub messages: u32,
    /// Faults raised (entries into the safe state).
    pub faults: u32,
    /// Ticks that ran the policy.
    pub policy_ticks: u32,
    /// [`TickMode::SensorSet`]: ticks that ran on an incomplete set (deadline or silence).
    pub incomplete_ticks: u32,
    /// Ticks that ran the policy on held readings (state Degraded).
    pub degraded_ticks: u32,
    /// Readings held, summed over ticks (a tick holding two sources counts two).
    pub held_readings: u32,
}

impl Counters {
    /// Every counter with its field name, for reports (JSON, Python dicts).
    pub fn named(&self) -> [(&'static str, u32); 10] {
        // Destructured, so that a new counter cannot be left out of the reports.
        let Counters {
            ticks,
            overruns,
            stale,
            rejected_frames,
            messages,
            faults,
            policy_ticks,
            incomplete_ticks,
            degraded_ticks,
            held_readings,
        } = *self;
        [
            ("ticks", ticks),
            ("policy_ticks", policy_ticks),
            ("overruns", overruns),
            ("incomplete_ticks", incomplete_ticks),
            ("stale", stale),
            ("faults", faults),
            ("rejected_frames", rejected_frames),
            ("messages", messages),
            ("degraded_ticks", degraded_ticks),
            ("held_readings", held_readings),
        ]
    }
}

/// Sensor sources, as `detail` of a status frame: joints are `0..16`, the base frames follow.
pub mod source {
    /// Base pose (z, pitch).
    pub const BASE_POSE: u16 = 0x100;
    /// Base velocity (vx, vz).
    pub const BASE_VELOCITY: u16 = 0x101;
    /// Base pitch rate.
    pub const BASE_RATE: u16 = 0x102;
}

#[derive(Clone, Copy, Debug)]
struct Reading<const N: usize> {
    values: [f32; N],
    at: Option<u64>,
}

impl<const N: usize> Reading<N> {
    const NONE: Self = Reading {
        values: [0.0; N],
        at: None,
    };
}

/// The controller (see the module doc). Holds the policy's workspace: tens of kB, so keep
/// it in a `static` on a microcontroller.
pub struct Controller<'a> {
    policy: Policy<'a>,
    ws: Workspace,
    config: ControllerConfig,
    /// The configuration as given, for graph 0's period (`config` scales its waits and
    /// timeouts to the current graph's).
    base_config: ControllerConfig,
    /// The control period and hinges of the current task's robot graph (graph 0 until a
    /// task names another).
    period: u64,
    joints: usize,
    graph: usize,
    task: Option<(u16, u16)>,
    joint: [Reading<2>; MAX_ACTIONS],
    pose: Reading<2>,
    velocity: Reading<2>,
    rate: Reading<1>,
    next_tick: u64,
    next_heartbeat: u64,
    state: NodeState,
    fault: (FaultCode, u16),
    cycle: u16,
    heartbeat_counter: u8,
    counters: Counters,
    outbox: heapless::Deque<Message, OUTBOX>,
    last_effort: [f32; MAX_ACTIONS],
    /// Sensor sources updated since the last tick: bit `k` joint `k`, bits 16–18 the base.
    updated: u32,
    /// Sources the last tick held, in `updated`'s layout.
    held: u32,
    /// When the newest reading of the current set arrived (the time held readings are
    /// extrapolated to).
    set_latest: u64,
    /// With a task of ground [`GROUND_ESTIMATE`]: the ground estimator's recent steps, and
    /// the ground it named last (announced in a GroundEstimate frame when it changes).
    window: GroundWindow,
    estimated: Option<u16>,
    /// The blob's ground row named [`ANY_ROW`], looked up once: a task told no ground
    /// runs on it when the blob has no estimator.
    any_ground: Option<u16>,
    /// The ground row the last policy tick read (its target, during a blend), and the
    /// blend under way: the row left and the cycles of it still to run.
    last_ground: Option<u16>,
    blend: Option<(u16, u16)>,
}

/// Bits of the base sources in `Controller::updated`.
const UPDATED_POSE: u32 = 1 << 16;
const UPDATED_VELOCITY: u32 = 1 << 17;
const UPDATED_RATE: u32 = 1 << 18;

impl<'a> Controller<'a> {
    /// A controller for `policy`, whose first tick is due at `now`.
    // Inlined, so that a small out-of-line function writing it into a static builds it
    // there (the firmware's `build_controller`): the controller holds its fixed-size
    // workspace and ground window (most of the firmware's 26.9 kB of static RAM), too much
    // for a stack temporary on a microcontroller.
    #[inline(always)]
    pub fn new(policy: Policy<'a>, config: ControllerConfig, now: u64) -> Self {
        let period = policy.manifest.control_period_us as u64;
        let joints = policy.manifest.arch.action_dim as usize;
        let any_ground = policy.ground_id(ANY_ROW);
        Controller {
            policy,
            ws: Workspace::new(),
            config,
            base_config: config,
            period,
            joints,
            graph: 0,
            task: None,
            joint: [Reading::NONE; MAX_ACTIONS],
            pose: Reading::NONE,
            velocity: Reading::NONE,
            rate: Reading::NONE,
            // On sensor sets, the first tick waits for the first set (or the silence
            // fallback); on the timer, it is due at once.
            next_tick: first_tick(&config, period, now),
            next_heartbeat: now,
            state: NodeState::Ready,
            fault: (FaultCode::None, 0),
            cycle: 0,
            heartbeat_counter: 0,
            counters: Counters::default(),
            outbox: heapless::Deque::new(),
            last_effort: [0.0; MAX_ACTIONS],
            updated: 0,
            held: 0,
            set_latest: now,
            window: GroundWindow::new(),
            estimated: None,
            any_ground,
            last_ground: None,
            blend: None,
        }
    }

    /// Follows a task selection to its robot's graph. A graph other than the current one
    /// (another skeleton, in a version-3 blob) restarts the controller as at boot: its
    /// readings belong to the other skeleton, so they are dropped, the state returns to
    /// Ready (zero effort, no fault for missing sensors) and the first tick waits for the
    /// new robot's first sensor set, at the new graph's control period (the configured set
    /// wait and sensor timeout scaled by it over graph 0's).
    fn follow_graph(&mut self, robot: u16, now: u64) {
        let Some(view) = self.policy.manifest.graph_of_robot(robot) else {
            return; // An unknown robot: the next tick faults with UnknownTask.
        };
        if view.index == self.graph {
            return;
        }
        self.graph = view.index;
        self.joints = view.action_dim;
        self.period = view.control_period_us as u64;
        // The set wait and the sensor timeout are times of the period: they scale with it.
        let base_period = self.policy.manifest.control_period_us.max(1) as u64;
        let scale = |t: u64| t.saturating_mul(self.period) / base_period;
        self.config.set_wait_us = scale(self.base_config.set_wait_us);
        self.config.sensor_timeout_us = scale(self.base_config.sensor_timeout_us);
        self.joint = [Reading::NONE; MAX_ACTIONS];
        self.pose = Reading::NONE;
        self.velocity = Reading::NONE;
        self.rate = Reading::NONE;
        self.updated = 0;
        self.held = 0;
        self.last_effort = [0.0; MAX_ACTIONS];
        self.last_ground = None;
        self.blend = None;
        self.next_tick = first_tick(&self.config, self.period, now);
        self.state = NodeState::Ready;
        self.fault = (FaultCode::None, 0);
        self.push_status();
    }

    /// The ground row of this policy tick, `ground` eased in over
    /// [`ControllerConfig::ground_blend_cycles`] cycles when it changed.
    fn ground_row(&mut self, ground: u16) -> GroundRow {
        let cycles = self.config.ground_blend_cycles;
        if let Some(prev) = self.last_ground.replace(ground) {
            if prev != ground && cycles > 0 {
                self.blend = Some((prev, cycles));
            }
        }
        match self.blend {
            Some((from, left)) if left > 0 => {
                self.blend = Some((from, left - 1));
                GroundRow::Blend {
                    from,
                    to: ground,
                    weight: left as f32 / (cycles as f32 + 1.0),
                }
            }
            _ => {
                self.blend = None;
                GroundRow::One(ground)
            }
        }
    }

    /// [`TickMode::SensorSet`]: how long after a tick a tick runs if no sensor arrives —
    /// half a period past the sensor timeout, so a set that is merely late (a busy host)
    /// is not mistaken for silence, and silence finds the readings stale.
    fn silence_fallback(&self) -> u64 {
        self.config.sensor_timeout_us + self.period / 2
    }

    /// The `updated` mask of a complete sensor set.
    fn complete_set(&self) -> u32 {
        ((1u32 << self.joints) - 1) | UPDATED_POSE | UPDATED_VELOCITY | UPDATED_RATE
    }

    /// Notes that `bit` was updated at `now`; with [`TickMode::SensorSet`], moves the next
    /// tick: to now if the set is complete, else to `set_wait_us` after its first frame.
    fn sensor_updated(&mut self, bit: u32, now: u64) {
        self.set_latest = now;
        if self.config.tick != TickMode::SensorSet {
            self.updated |= bit;
            return;
        }
        if self.updated == 0 {
            // A set has begun: wait for it (this replaces the silence fallback, which
            // would otherwise cut a slow link's set in two).
            self.next_tick = now + self.config.set_wait_us;
        }
        self.updated |= bit;
        if self.updated == self.complete_set() {
            self.next_tick = now;
        }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy<'a> {
        &self.policy
    }

    /// The control period, µs.
    pub fn period_us(&self) -> u64 {
        self.period
    }

    /// Current state.
    pub fn state(&self) -> NodeState {
        self.state
    }

    /// The sources the last tick held (bit `k` joint `k`, bits 16, 17, 18 base pose,
    /// velocity, rate); 0 when it ran on a complete set.
    pub fn held(&self) -> u32 {
        self.held
    }

    /// Current fault and its detail.
    pub fn fault(&self) -> (FaultCode, u16) {
        self.fault
    }

    /// Runs the policy once on a raw flat observation, outside the control loop and with the
    /// controller's own workspace (no second one in RAM): for self-tests such as the
    /// firmware's probe vectors ([`crate::model::probe_input`]). Changes no state.
    pub fn evaluate(
        &mut self,
        obs: &[f32],
        robot: u16,
        ground: u16,
        action: &mut [f32],
    ) -> Result<usize, crate::model::ForwardError> {
        forward(&self.policy, &mut self.ws, obs, robot, ground, action)
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The selected task, if any.
    pub fn task(&self) -> Option<(u16, u16)> {
        self.task
    }

    /// When `poll` next has work (a tick or a heartbeat), µs.
    pub fn poll_at(&self) -> u64 {
        if !self.outbox.is_empty() {
            return 0;
        }
        if self.config.heartbeat_us > 0 {
            self.next_tick.min(self.next_heartbeat)
        } else {
            self.next_tick
        }
    }

    /// Counts a frame that failed to decode (the caller's decoder saw it).
    pub fn on_rejected_frame(&mut self) {
        self.counters.rejected_frames = self.counters.rejected_frames.wrapping_add(1);
    }

    /// Records a message received at `now`. Messages the controller sends (commands,
    /// status) or does not use (other nodes' heartbeats, SYNC) are ignored.
    pub fn on_message(&mut self, msg: Message, now: u64) {
        self.counters.messages = self.counters.messages.wrapping_add(1);
        match msg {
            Message::TaskSelect { robot, ground } => {
                let estimating = self
                    .task
                    .is_some_and(|(r, g)| r == robot && g == GROUND_ESTIMATE);
                if ground == GROUND_ESTIMATE && !estimating {
                    // Estimation starts (or restarts for another robot) from an empty window.
                    self.window.clear();
                    self.estimated = None;
                }
                self.task = Some((robot, ground));
                self.follow_graph(robot, now);
            }
            Message::JointSensor {
                joint,
                angle,
                velocity,
            } => {
                if let Some(r) = self.joint.get_mut(joint as usize) {
                    *r = Reading {
                        values: [angle, velocity],
                        at: Some(now),
                    };
                    if (joint as usize) < self.joints {
                        self.sensor_updated(1 << joint, now);
                    }
                }
            }
            Message::BasePose { z, pitch } => {
                self.pose = Reading {
                    values: [z, pitch],
                    at: Some(now),
                };
                self.sensor_updated(UPDATED_POSE, now);
            }
            Message::BaseVelocity { vx, vz } => {
                self.velocity = Reading {
                    values: [vx, vz],
                    at: Some(now),
                };
                self.sensor_updated(UPDATED_VELOCITY, now);
            }
            Message::BaseRate { pitch_rate } => {
                self.rate = Reading {
                    values: [pitch_rate],
                    at: Some(now),
                };
                self.sensor_updated(UPDATED_RATE, now);
            }
            Message::Sync { .. }
            | Message::Command { .. }
            | Message::Heartbeat { .. }
            | Message::Status { .. }
            | Message::GroundEstimate { .. } => {}
        }
    }

    /// Runs what is due at `now` and returns the next message to send, if any. Call until
    /// it returns `None`.
    pub fn poll(&mut self, now: u64) -> Option<Message> {
        if let Some(m) = self.outbox.pop_front() {
            return Some(m);
        }
        if now >= self.next_tick {
            match self.config.tick {
                TickMode::Timer => {
                    // Skip ticks missed entirely: run only the latest due one.
                    let late = (now - self.next_tick) / self.period;
                    if late > 0 {
                        self.counters.overruns = self.counters.overruns.wrapping_add(late as u32);
                        self.next_tick += late * self.period;
                    }
                    self.tick(now);
                    self.next_tick += self.period;
                }
                TickMode::SensorSet => {
                    if self.updated != self.complete_set() {
                        self.counters.incomplete_ticks =
                            self.counters.incomplete_ticks.wrapping_add(1);
                    }
                    // After a tick on fresh frames, a set that is merely late must not be
                    // taken for silence; once silent, tick every period, so that held
                    // readings run out on time.
                    let heard = self.updated != 0;
                    self.tick(now);
                    self.next_tick = now
                        + if heard {
                            self.silence_fallback()
                        } else {
                            self.period
                        };
                }
            }
        }
        if self.config.heartbeat_us > 0 && now >= self.next_heartbeat {
            self.heartbeat_counter = self.heartbeat_counter.wrapping_add(1);
            let _ = self.outbox.push_back(Message::Heartbeat {
                node: self.config.node_id,
                state: self.state,
                counter: self.heartbeat_counter,
            });
            while self.next_heartbeat <= now {
                self.next_heartbeat += self.config.heartbeat_us;
            }
        }
        self.outbox.pop_front()
    }

    /// Checks the task and every sensor; returns the sources to hold (missing from this
    /// set, their last reading within the hold window), or the fault.
    fn check(&self, now: u64) -> Result<u32, (FaultCode, u16)> {
        let Some((robot, ground)) = self.task else {
            return Err((FaultCode::NoTask, 0));
        };
        let m = &self.policy.manifest;
        // A task told no ground runs on the estimator's ground, else the blob's `any` row.
        let estimate =
            ground == GROUND_ESTIMATE && (m.estimator.is_some() || self.any_ground.is_some());
        if (m.arch.model.uses_robot() && robot as usize >= m.robots.len())
            || (m.arch.model.uses_env() && ground as usize >= m.grounds.len() && !estimate)
            || m.graph_of_robot(robot).map(|v| v.index) != Some(self.graph)
        {
            return Err((FaultCode::UnknownTask, 0));
        }
        let hold_us = self.config.sensor_timeout_us
            + u64::from(self.config.hold_periods).saturating_mul(self.period);
        let within =
            |at: Option<u64>, limit: u64| at.is_some_and(|t| now.saturating_sub(t) <= limit);
        let mut held = 0u32;
        let sources = self
            .joint
            .iter()
            .take(self.joints)
            .enumerate()
            .map(|(k, r)| (k as u16, r.at, &r.values[..], self.config.max_angle))
            .chain([
                (
                    source::BASE_POSE,
                    self.pose.at,
                    &self.pose.values[..],
                    self.config.max_height,
                ),
                (
                    source::BASE_VELOCITY,
                    self.velocity.at,
                    &self.velocity.values[..],
                    self.config.max_velocity,
                ),
                (
                    source::BASE_RATE,
                    self.rate.at,
                    &self.rate.values[..],
                    self.config.max_velocity,
                ),
            ]);
        for (src, at, values, limit) in sources {
            let bit = source_bit(src);
            if self.updated & bit == 0 {
                // Missing from this set: held while within the hold window.
                if !within(at, hold_us) {
                    return Err((FaultCode::SensorTimeout, src));
                }
                held |= bit;
            } else if !within(at, self.config.sensor_timeout_us) {
                return Err((FaultCode::SensorTimeout, src));
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err((FaultCode::SensorNonFinite, src));
            }
            // Joint frames carry an angle then a velocity: each has its own limit.
            let limits = if src < 0x100 {
                [limit, self.config.max_velocity]
            } else {
                [limit, limit]
            };
            if values.iter().zip(limits).any(|(v, l)| v.abs() > l) {
                return Err((FaultCode::SensorOutOfRange, src));
            }
        }
        Ok(held)
    }

    fn tick(&mut self, now: u64) {
        self.counters.ticks = self.counters.ticks.wrapping_add(1);
        self.cycle = self.cycle.wrapping_add(1);
        let mut effort = [0.0f32; MAX_ACTIONS];
        let outcome = self.check(now).and_then(|held| {
            let mut angles = [0.0f32; MAX_ACTIONS];
            let mut vels = [0.0f32; MAX_ACTIONS];
            for (k, r) in self.joint.iter().take(self.joints).enumerate() {
                if let (Some(a), Some(v)) = (angles.get_mut(k), vels.get_mut(k)) {
                    *a = r.values[0];
                    *v = r.values[1];
                }
            }
            let base = [
                self.pose.values[0],
                self.pose.values[1],
                self.velocity.values[0],
                self.velocity.values[1],
                self.rate.values[0],
            ];
            let mut obs = [0.0f32; MAX_OBS];
            let n = assemble_observation(
                base,
                angles.get(..self.joints).unwrap_or(&[]),
                vels.get(..self.joints).unwrap_or(&[]),
                &mut obs,
            )
            .ok_or((FaultCode::SensorOutOfRange, 0))?;
            if self.config.extrapolate_held && held != 0 {
                // To the newest reading of this set; on silence, to now.
                let to = if self.updated != 0 {
                    self.set_latest
                } else {
                    now
                };
                let readings = self.joint.get(..self.joints).unwrap_or(&[]);
                extrapolate(
                    obs.get_mut(..n).unwrap_or(&mut []),
                    held,
                    readings,
                    &self.pose,
                    to,
                );
            }
            let (robot, mut ground) = self.task.unwrap_or((0, 0));
            if ground == GROUND_ESTIMATE && self.policy.manifest.estimator.is_none() {
                // No estimator: the row for a ground the policy is not told (`check` found it).
                ground = self.any_ground.unwrap_or(ground);
            } else if ground == GROUND_ESTIMATE {
                let joints = self.joints.min(MAX_ACTIONS);
                let obs = obs.get(..n).unwrap_or(&[]);
                let prev = self.last_effort.get(..joints).unwrap_or(&[]);
                self.window
                    .push(&self.policy, obs, prev)
                    .and_then(|()| self.window.estimate(&self.policy, robot))
                    .map(|g| ground = g)
                    .map_err(|_| (FaultCode::SensorNonFinite, 0))?;
                if self.estimated != Some(ground) {
                    self.estimated = Some(ground);
                    let _ = self.outbox.push_back(Message::GroundEstimate {
                        ground,
                        cycle: self.cycle,
                    });
                }
            }
            let row = self.ground_row(ground);
            forward_blended(
                &self.policy,
                &mut self.ws,
                obs.get(..n).unwrap_or(&[]),
                robot,
                row,
                &mut effort,
            )
            .map_err(|_| (FaultCode::SensorNonFinite, 0))?;
            Ok(held)
        });
        self.held = *outcome.as_ref().unwrap_or(&0);
        // The next set starts empty.
        self.updated = 0;
        match outcome {
            Ok(held) => {
                self.counters.policy_ticks = self.counters.policy_ticks.wrapping_add(1);
                let (state, fault) = if held == 0 {
                    (NodeState::Running, (FaultCode::None, 0))
                } else {
                    self.counters.degraded_ticks = self.counters.degraded_ticks.wrapping_add(1);
                    self.counters.held_readings =
                        self.counters.held_readings.wrapping_add(held.count_ones());
                    (
                        NodeState::Degraded,
                        (FaultCode::SensorHeld, held_detail(held)),
                    )
                };
                if self.state != state {
                    self.state = state;
                    self.fault = fault;
                    self.push_status();
                }
            }
            Err((code, detail)) => {
                if code == FaultCode::SensorTimeout {
                    self.counters.stale = self.counters.stale.wrapping_add(1);
                }
                // The safe state: zero effort, or damping against the last valid velocity.
                for (k, e) in effort.iter_mut().enumerate().take(self.joints) {
                    let v = self.joint.get(k).map_or(0.0, |r| r.values[1]);
                    let v = if v.is_finite() { v } else { 0.0 };
                    *e = (-self.config.safe_damping * v).clamp(-1.0, 1.0);
                }
                // From Running, any failure is a fault; while still Ready (booting), only a
                // wrong task is — sensors and the task may simply not have arrived yet.
                let entering = match self.state {
                    NodeState::Running | NodeState::Degraded => true,
                    NodeState::SafeStop => false,
                    _ => !matches!(code, FaultCode::NoTask | FaultCode::SensorTimeout),
                };
                if entering || (self.state == NodeState::SafeStop && self.fault.0 != code) {
                    if entering {
                        self.counters.faults = self.counters.faults.wrapping_add(1);
                    }
                    self.state = NodeState::SafeStop;
                    self.fault = (code, detail);
                    self.push_status();
                }
            }
        }
        // Copies go joint after joint, so a burst of losses does not take every copy of one.
        for _ in 0..self.config.command_repeat.clamp(1, MAX_COMMAND_REPEAT) {
            for (k, e) in effort.iter().enumerate().take(self.joints) {
                let _ = self.outbox.push_back(Message::Command {
                    joint: k as u8,
                    effort: *e,
                    cycle: self.cycle,
                });
            }
        }
        self.last_effort = effort;
    }

    fn push_status(&mut self) {
        let _ = self.outbox.push_back(Message::Status {
            state: self.state,
            fault: self.fault.0,
            detail: self.fault.1,
            cycle: self.cycle,
            faults: self.counters.faults as u16,
        });
    }

    /// The ground the estimator named at the last tick that ran it (with a task of ground
    /// [`GROUND_ESTIMATE`]; `None` before its first estimate).
    pub fn estimated_ground(&self) -> Option<u16> {
        self.estimated
    }

    /// The efforts of the last tick (for logs and tests).
    pub fn last_effort(&self) -> &[f32] {
        self.last_effort.get(..self.joints).unwrap_or(&[])
    }
}

/// When the first tick after a (re)start is due: at once on the timer; on sensor sets, when
/// the silence fallback would run it if no set arrives.
fn first_tick(config: &ControllerConfig, period: u64, now: u64) -> u64 {
    match config.tick {
        TickMode::Timer => now,
        TickMode::SensorSet => now + config.sensor_timeout_us + period / 2,
    }
}

/// Extrapolates the held joint angles and torso pose in the flat observation `obs` to time
/// `to` (µs): each by its reading's age ([`advance_frame`]); the velocity frames are used
/// as they are.
fn extrapolate(obs: &mut [f32], held: u32, joints: &[Reading<2>], pose: &Reading<2>, to: u64) {
    let age = |at: Option<u64>| at.map_or(0.0, |t| to.saturating_sub(t) as f32 * 1e-6);
    let n = joints.len();
    for (k, r) in joints.iter().enumerate() {
        if held & source_bit(k as u16) != 0 {
            advance_frame(obs, n, k, age(r.at));
        }
    }
    if held & UPDATED_POSE != 0 {
        advance_frame(obs, n, n, age(pose.at));
    }
}

/// A sensor source's bit in the `updated` and `held` masks.
fn source_bit(src: u16) -> u32 {
    match src {
        source::BASE_POSE => UPDATED_POSE,
        source::BASE_VELOCITY => UPDATED_VELOCITY,
        source::BASE_RATE => UPDATED_RATE,
        k => 1u32.checked_shl(u32::from(k)).unwrap_or(0),
    }
}

/// A held-sources mask as a status frame's 16-bit detail: bit `k` joint `k` for `k` < 12,
/// bit 12 any joint from 12 up, bits 13, 14, 15 base pose, velocity, rate.
pub fn held_detail(held: u32) -> u16 {
    let joints = held & 0xFFFF;
    let low = (joints & 0x0FFF) as u16;
    let high = if joints >> 12 != 0 { 1 << 12 } else { 0 };
    let base = ((held >> 16) & 0b111) as u16;
    low | high | (base << 13)
}
