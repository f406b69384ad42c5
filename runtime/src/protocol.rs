//! The bus messages of a control loop and their two encodings: CAN 2.0 frames (11-bit ids,
//! ≤ 8 data bytes) and serial frames (postcard + CRC-32 + COBS). The wire format is specified
//! in `runtime/PROTOCOL.md`.
//!
//! Who validates what: decoders ([`decode_can`], [`SerialDecoder`]) check ids, lengths, CRC
//! and framing and yield a [`Message`] or a [`FrameError`]; they never panic on any bytes.
//! Values are carried as sent (IEEE f32, bit-exact in both encodings); whether they are
//! finite and in range is the controller's business. Enumerations over wire values keep
//! unknown codes (`Unknown(raw)`) instead of failing.

use serde::{Deserialize, Serialize};

/// Most joints a bus addresses.
pub const MAX_JOINTS: usize = 16;

/// CAN id of SYNC (as CANopen's).
pub const ID_SYNC: u16 = 0x080;
/// CAN id of the controller's status / fault frame.
pub const ID_STATUS: u16 = 0x0A0;
/// CAN id of task select.
pub const ID_TASK: u16 = 0x0F0;
/// CAN id of the controller's ground estimate.
pub const ID_GROUND_ESTIMATE: u16 = 0x0A1;
/// The ground of a [`Message::TaskSelect`] that names none: the controller estimates the
/// ground with the blob's ground estimator (`crate::estimator`).
pub const GROUND_ESTIMATE: u16 = 0xFFFF;
/// CAN id of joint `k`'s sensor frame: `ID_JOINT_SENSOR + k`.
pub const ID_JOINT_SENSOR: u16 = 0x180;
/// CAN id of the base pose frame.
pub const ID_BASE_POSE: u16 = 0x190;
/// CAN id of the base velocity frame.
pub const ID_BASE_VELOCITY: u16 = 0x191;
/// CAN id of the base pitch-rate frame.
pub const ID_BASE_RATE: u16 = 0x192;
/// CAN id of joint `k`'s command frame: `ID_COMMAND + k`.
pub const ID_COMMAND: u16 = 0x200;
/// CAN id of node `n`'s heartbeat: `ID_HEARTBEAT + n` (as CANopen's).
pub const ID_HEARTBEAT: u16 = 0x700;

/// A node's state, as reported in heartbeats and status frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "u8", into = "u8")]
pub enum NodeState {
    /// Waiting for a task and a complete sensor set.
    Ready,
    /// Running the policy.
    Running,
    /// In the safe state because of a fault.
    SafeStop,
    /// Running the policy on held readings: part of the last sensor set was missing (the
    /// status frame's fault is `SensorHeld`, its detail the held sources).
    Degraded,
    /// A code this version does not know.
    Unknown(u8),
}

impl From<u8> for NodeState {
    fn from(v: u8) -> Self {
        match v {
            1 => NodeState::Ready,
            2 => NodeState::Running,
            3 => NodeState::SafeStop,
            4 => NodeState::Degraded,
            x => NodeState::Unknown(x),
        }
    }
}

impl From<NodeState> for u8 {
    fn from(s: NodeState) -> u8 {
        match s {
            NodeState::Ready => 1,
            NodeState::Running => 2,
            NodeState::SafeStop => 3,
            NodeState::Degraded => 4,
            NodeState::Unknown(x) => x,
        }
    }
}

/// Why the controller is in its safe state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "u8", into = "u8")]
pub enum FaultCode {
    /// No fault.
    None,
    /// A sensor value is older than the timeout (`detail`: the source, see PROTOCOL.md).
    SensorTimeout,
    /// A sensor value is NaN or infinite.
    SensorNonFinite,
    /// A sensor value is outside its plausible range.
    SensorOutOfRange,
    /// The selected robot or ground is not in the policy's tables.
    UnknownTask,
    /// No task has been selected.
    NoTask,
    /// Not a fault: sensor readings are held (state `Degraded`; `detail`: the held
    /// sources, see PROTOCOL.md).
    SensorHeld,
    /// A code this version does not know.
    Unknown(u8),
}

impl From<u8> for FaultCode {
    fn from(v: u8) -> Self {
        match v {
            0 => FaultCode::None,
            1 => FaultCode::SensorTimeout,
            2 => FaultCode::SensorNonFinite,
            3 => FaultCode::SensorOutOfRange,
            4 => FaultCode::UnknownTask,
            5 => FaultCode::NoTask,
            6 => FaultCode::SensorHeld,
            x => FaultCode::Unknown(x),
        }
    }
}

impl From<FaultCode> for u8 {
    fn from(f: FaultCode) -> u8 {
        match f {
            FaultCode::None => 0,
            FaultCode::SensorTimeout => 1,
            FaultCode::SensorNonFinite => 2,
            FaultCode::SensorOutOfRange => 3,
            FaultCode::UnknownTask => 4,
            FaultCode::NoTask => 5,
            FaultCode::SensorHeld => 6,
            FaultCode::Unknown(x) => x,
        }
    }
}

/// One bus message.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// Cycle marker from the robot (CANopen SYNC).
    Sync {
        /// Robot's cycle counter.
        cycle: u16,
    },
    /// Select the task: the embedding rows of robot and ground; may change at any time.
    TaskSelect {
        /// Robot id.
        robot: u16,
        /// Ground id.
        ground: u16,
    },
    /// A hinge's angle (rad) and angular velocity (rad/s), MuJoCo's sign convention.
    JointSensor {
        /// Hinge index.
        joint: u8,
        /// Angle, rad.
        angle: f32,
        /// Angular velocity, rad/s.
        velocity: f32,
    },
    /// Torso height (m) and pitch (rad).
    BasePose {
        /// Height, m.
        z: f32,
        /// Pitch, rad.
        pitch: f32,
    },
    /// Torso velocity (m/s).
    BaseVelocity {
        /// Forward, m/s.
        vx: f32,
        /// Up, m/s.
        vz: f32,
    },
    /// Torso pitch rate (rad/s).
    BaseRate {
        /// Pitch rate, rad/s.
        pitch_rate: f32,
    },
    /// Actuator command for one hinge: normalised effort in [−1, 1] (torque = gear × effort).
    Command {
        /// Hinge index.
        joint: u8,
        /// Normalised effort.
        effort: f32,
        /// Controller cycle that computed it.
        cycle: u16,
    },
    /// Liveness of a node.
    Heartbeat {
        /// Node id (0–127).
        node: u8,
        /// State.
        state: NodeState,
        /// Wrapping counter.
        counter: u8,
    },
    /// Controller status; sent on every state change (a fault frame carries the reason).
    Status {
        /// State.
        state: NodeState,
        /// Fault reason.
        fault: FaultCode,
        /// Fault detail (e.g. which sensor).
        detail: u16,
        /// Controller cycle.
        cycle: u16,
        /// Faults raised so far (wrapping).
        faults: u16,
    },
    /// The ground the controller's estimator names (controller → bus), sent when a task
    /// selects [`GROUND_ESTIMATE`] and whenever the estimate changes.
    GroundEstimate {
        /// Ground id (embedding row).
        ground: u16,
        /// Controller cycle of the estimate.
        cycle: u16,
    },
}

/// Why bytes or a frame did not decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameError {
    /// An 11-bit id this protocol does not use.
    UnknownId(u16),
    /// An extended (29-bit) id.
    ExtendedId,
    /// A remote frame.
    RemoteFrame,
    /// The data length does not match the id.
    BadLength {
        /// The id.
        id: u16,
        /// Data bytes.
        len: usize,
    },
    /// A field is out of its encoding's range (e.g. joint ≥ 16, node ≥ 128).
    BadField,
    /// Serial: the CRC does not match.
    Crc,
    /// Serial: the COBS framing is broken.
    Cobs,
    /// Serial: the payload is not a message.
    Payload,
    /// Serial: a frame longer than the decoder's buffer (skipped to the next delimiter).
    TooLong,
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            FrameError::UnknownId(id) => write!(f, "unknown CAN id 0x{id:03x}"),
            FrameError::ExtendedId => write!(f, "extended CAN ids are not used"),
            FrameError::RemoteFrame => write!(f, "remote frames are not used"),
            FrameError::BadLength { id, len } => {
                write!(f, "CAN id 0x{id:03x} with {len} data bytes")
            }
            FrameError::BadField => write!(f, "a field is out of range"),
            FrameError::Crc => write!(f, "serial frame CRC mismatch"),
            FrameError::Cobs => write!(f, "serial frame COBS error"),
            FrameError::Payload => write!(f, "serial payload is not a message"),
            FrameError::TooLong => write!(f, "serial frame too long"),
        }
    }
}

/// A classic CAN 2.0 data frame with an 11-bit id.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CanFrame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A data frame; `None` if `id` is not 11-bit or `data` is longer than 8 bytes.
    pub fn new(id: u16, data: &[u8]) -> Option<CanFrame> {
        if id > 0x7FF || data.len() > 8 {
            return None;
        }
        let mut d = [0u8; 8];
        d.get_mut(..data.len())?.copy_from_slice(data);
        Some(CanFrame {
            id,
            len: data.len() as u8,
            data: d,
        })
    }
    /// The 11-bit id.
    pub fn id(&self) -> u16 {
        self.id
    }
    /// The data bytes.
    pub fn data(&self) -> &[u8] {
        self.data.get(..self.len as usize).unwrap_or(&[])
    }
}

impl embedded_can::Frame for CanFrame {
    fn new(id: impl Into<embedded_can::Id>, data: &[u8]) -> Option<Self> {
        match id.into() {
            embedded_can::Id::Standard(s) => CanFrame::new(s.as_raw(), data),
            embedded_can::Id::Extended(_) => None,
        }
    }
    fn new_remote(_id: impl Into<embedded_can::Id>, _dlc: usize) -> Option<Self> {
        None
    }
    fn is_extended(&self) -> bool {
        false
    }
    fn is_remote_frame(&self) -> bool {
        false
    }
    fn id(&self) -> embedded_can::Id {
        match embedded_can::StandardId::new(self.id) {
            Some(s) => embedded_can::Id::Standard(s),
            None => embedded_can::Id::Standard(embedded_can::StandardId::ZERO),
        }
    }
    fn dlc(&self) -> usize {
        self.len as usize
    }
    fn data(&self) -> &[u8] {
        CanFrame::data(self)
    }
}

use crate::le::{f32_at, u16_at};

fn byte(d: &[u8], at: usize) -> u8 {
    d.get(at).copied().unwrap_or(0)
}

/// Encodes a message as a CAN frame (`None` if a field does not fit the id map: joint ≥ 16
/// or node ≥ 128).
pub fn encode_can(msg: &Message) -> Option<CanFrame> {
    let mut b = [0u8; 8];
    let mut put = |at: usize, bytes: &[u8]| {
        if let Some(s) = b.get_mut(at..at + bytes.len()) {
            s.copy_from_slice(bytes);
        }
    };
    let (id, len) = match *msg {
        Message::Sync { cycle } => {
            put(0, &cycle.to_le_bytes());
            (ID_SYNC, 2)
        }
        Message::TaskSelect { robot, ground } => {
            put(0, &robot.to_le_bytes());
            put(2, &ground.to_le_bytes());
            (ID_TASK, 4)
        }
        Message::JointSensor {
            joint,
            angle,
            velocity,
        } => {
            if joint as usize >= MAX_JOINTS {
                return None;
            }
            put(0, &angle.to_le_bytes());
            put(4, &velocity.to_le_bytes());
            (ID_JOINT_SENSOR + joint as u16, 8)
        }
        Message::BasePose { z, pitch } => {
            put(0, &z.to_le_bytes());
            put(4, &pitch.to_le_bytes());
            (ID_BASE_POSE, 8)
        }
        Message::BaseVelocity { vx, vz } => {
            put(0, &vx.to_le_bytes());
            put(4, &vz.to_le_bytes());
            (ID_BASE_VELOCITY, 8)
        }
        Message::BaseRate { pitch_rate } => {
            put(0, &pitch_rate.to_le_bytes());
            (ID_BASE_RATE, 4)
        }
        Message::Command {
            joint,
            effort,
            cycle,
        } => {
            if joint as usize >= MAX_JOINTS {
                return None;
            }
            put(0, &effort.to_le_bytes());
            put(4, &cycle.to_le_bytes());
            (ID_COMMAND + joint as u16, 6)
        }
        Message::Heartbeat {
            node,
            state,
            counter,
        } => {
            if node >= 128 {
                return None;
            }
            put(0, &[u8::from(state), counter]);
            (ID_HEARTBEAT + node as u16, 2)
        }
        Message::Status {
            state,
            fault,
            detail,
            cycle,
            faults,
        } => {
            put(0, &[u8::from(state), u8::from(fault)]);
            put(2, &detail.to_le_bytes());
            put(4, &cycle.to_le_bytes());
            put(6, &faults.to_le_bytes());
            (ID_STATUS, 8)
        }
        Message::GroundEstimate { ground, cycle } => {
            put(0, &ground.to_le_bytes());
            put(2, &cycle.to_le_bytes());
            (ID_GROUND_ESTIMATE, 4)
        }
    };
    CanFrame::new(id, b.get(..len)?)
}

/// Decodes a CAN frame (any id, any data) into a message.
pub fn decode_can(frame: &CanFrame) -> Result<Message, FrameError> {
    let (id, d) = (frame.id(), frame.data());
    let need = |n: usize| {
        if d.len() == n {
            Ok(())
        } else {
            Err(FrameError::BadLength { id, len: d.len() })
        }
    };
    Ok(match id {
        ID_SYNC => {
            need(2)?;
            Message::Sync {
                cycle: u16_at(d, 0),
            }
        }
        ID_TASK => {
            need(4)?;
            Message::TaskSelect {
                robot: u16_at(d, 0),
                ground: u16_at(d, 2),
            }
        }
        ID_BASE_POSE => {
            need(8)?;
            Message::BasePose {
                z: f32_at(d, 0),
                pitch: f32_at(d, 4),
            }
        }
        ID_BASE_VELOCITY => {
            need(8)?;
            Message::BaseVelocity {
                vx: f32_at(d, 0),
                vz: f32_at(d, 4),
            }
        }
        ID_BASE_RATE => {
            need(4)?;
            Message::BaseRate {
                pitch_rate: f32_at(d, 0),
            }
        }
        ID_GROUND_ESTIMATE => {
            need(4)?;
            Message::GroundEstimate {
                ground: u16_at(d, 0),
                cycle: u16_at(d, 2),
            }
        }
        ID_STATUS => {
            need(8)?;
            Message::Status {
                state: NodeState::from(byte(d, 0)),
                fault: FaultCode::from(byte(d, 1)),
                detail: u16_at(d, 2),
                cycle: u16_at(d, 4),
                faults: u16_at(d, 6),
            }
        }
        id if (ID_JOINT_SENSOR..ID_JOINT_SENSOR + MAX_JOINTS as u16).contains(&id) => {
            need(8)?;
            Message::JointSensor {
                joint: (id - ID_JOINT_SENSOR) as u8,
                angle: f32_at(d, 0),
                velocity: f32_at(d, 4),
            }
        }
        id if (ID_COMMAND..ID_COMMAND + MAX_JOINTS as u16).contains(&id) => {
            need(6)?;
            Message::Command {
                joint: (id - ID_COMMAND) as u8,
                effort: f32_at(d, 0),
                cycle: u16_at(d, 4),
            }
        }
        id if (ID_HEARTBEAT..ID_HEARTBEAT + 128).contains(&id) => {
            need(2)?;
            Message::Heartbeat {
                node: (id - ID_HEARTBEAT) as u8,
                state: NodeState::from(byte(d, 0)),
                counter: byte(d, 1),
            }
        }
        id => return Err(FrameError::UnknownId(id)),
    })
}

/// Longest serial frame on the wire: postcard payload (≤ 17 bytes) + CRC-32, COBS-encoded,
/// plus the 0x00 delimiter.
pub const MAX_SERIAL_FRAME: usize = 32;

/// Encodes a message as one serial frame into `out` (COBS of `postcard(msg) ‖ crc32_le`,
/// then 0x00); returns the frame length.
pub fn encode_serial(msg: &Message, out: &mut [u8]) -> Result<usize, FrameError> {
    let mut raw = [0u8; MAX_SERIAL_FRAME];
    let n = postcard::to_slice(msg, &mut raw)
        .map_err(|_| FrameError::Payload)?
        .len();
    let crc = crate::blob::crc32(raw.get(..n).ok_or(FrameError::Payload)?);
    raw.get_mut(n..n + 4)
        .ok_or(FrameError::TooLong)?
        .copy_from_slice(&crc.to_le_bytes());
    let enc = cobs::try_encode(raw.get(..n + 4).ok_or(FrameError::TooLong)?, out)
        .map_err(|_| FrameError::TooLong)?;
    *out.get_mut(enc).ok_or(FrameError::TooLong)? = 0;
    Ok(enc + 1)
}

/// Decodes one serial frame's bytes (without the 0x00 delimiter).
pub fn decode_serial(frame: &[u8]) -> Result<Message, FrameError> {
    let mut buf = [0u8; MAX_SERIAL_FRAME];
    if frame.len() > buf.len() {
        return Err(FrameError::TooLong);
    }
    let n = cobs::decode(frame, &mut buf)
        .map_err(|_| FrameError::Cobs)?
        .frame_size();
    if n < 5 {
        return Err(FrameError::Payload);
    }
    let (payload, crc) = buf.get(..n).ok_or(FrameError::Cobs)?.split_at(n - 4);
    let stored = <[u8; 4]>::try_from(crc)
        .map(u32::from_le_bytes)
        .map_err(|_| FrameError::Crc)?;
    if crate::blob::crc32(payload) != stored {
        return Err(FrameError::Crc);
    }
    let (msg, rest) =
        postcard::take_from_bytes::<Message>(payload).map_err(|_| FrameError::Payload)?;
    if !rest.is_empty() {
        return Err(FrameError::Payload);
    }
    Ok(msg)
}

/// A streaming serial decoder: feed bytes as they arrive; each 0x00 ends a frame.
#[derive(Clone, Debug)]
pub struct SerialDecoder {
    buf: [u8; MAX_SERIAL_FRAME],
    len: usize,
    overflow: bool,
}

impl Default for SerialDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl SerialDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        SerialDecoder {
            buf: [0; MAX_SERIAL_FRAME],
            len: 0,
            overflow: false,
        }
    }

    /// Feeds one byte; at a delimiter, returns the frame's message or error.
    pub fn feed(&mut self, byte: u8) -> Option<Result<Message, FrameError>> {
        if byte == 0 {
            let result = if self.overflow {
                Err(FrameError::TooLong)
            } else if self.len == 0 {
                // Back-to-back delimiters: nothing to report.
                return None;
            } else {
                decode_serial(self.buf.get(..self.len).unwrap_or(&[]))
            };
            self.len = 0;
            self.overflow = false;
            return Some(result);
        }
        match self.buf.get_mut(self.len) {
            Some(slot) => {
                *slot = byte;
                self.len += 1;
            }
            None => self.overflow = true,
        }
        None
    }
}
