//! The bus protocol from Python: CAN frames of `runtime/PROTOCOL.md` to and from message
//! dicts (`encode_can`, `decode_can`), and the runtime's sans-IO controller (`Controller`),
//! so that python-can — or any CAN library — can carry a strider control loop.
//!
//! A message is a dict with `"type"` (the `Message` variant's name) and its fields by name;
//! `state` and `fault` are the protocol's raw codes (ints).

use crate::value_error;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::path::PathBuf;
use strider_runtime::blob::Policy as BlobPolicy;
use strider_runtime::controller::{Controller as RuntimeController, ControllerConfig, TickMode};
use strider_runtime::protocol::{decode_can, encode_can, CanFrame, Message};

/// `msg` as a dict.
pub fn message_dict<'py>(py: Python<'py>, msg: &Message) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let ty = match *msg {
        Message::Sync { cycle } => {
            d.set_item("cycle", cycle)?;
            "Sync"
        }
        Message::TaskSelect { robot, ground } => {
            d.set_item("robot", robot)?;
            d.set_item("ground", ground)?;
            "TaskSelect"
        }
        Message::JointSensor {
            joint,
            angle,
            velocity,
        } => {
            d.set_item("joint", joint)?;
            d.set_item("angle", angle)?;
            d.set_item("velocity", velocity)?;
            "JointSensor"
        }
        Message::BasePose { z, pitch } => {
            d.set_item("z", z)?;
            d.set_item("pitch", pitch)?;
            "BasePose"
        }
        Message::BaseVelocity { vx, vz } => {
            d.set_item("vx", vx)?;
            d.set_item("vz", vz)?;
            "BaseVelocity"
        }
        Message::BaseRate { pitch_rate } => {
            d.set_item("pitch_rate", pitch_rate)?;
            "BaseRate"
        }
        Message::Command {
            joint,
            effort,
            cycle,
        } => {
            d.set_item("joint", joint)?;
            d.set_item("effort", effort)?;
            d.set_item("cycle", cycle)?;
            "Command"
        }
        Message::Heartbeat {
            node,
            state,
            counter,
        } => {
            d.set_item("node", node)?;
            d.set_item("state", u8::from(state))?;
            d.set_item("counter", counter)?;
            "Heartbeat"
        }
        Message::Status {
            state,
            fault,
            detail,
            cycle,
            faults,
        } => {
            d.set_item("state", u8::from(state))?;
            d.set_item("fault", u8::from(fault))?;
            d.set_item("detail", detail)?;
            d.set_item("cycle", cycle)?;
            d.set_item("faults", faults)?;
            "Status"
        }
        Message::GroundEstimate { ground, cycle } => {
            d.set_item("ground", ground)?;
            d.set_item("cycle", cycle)?;
            "GroundEstimate"
        }
    };
    d.set_item("type", ty)?;
    Ok(d)
}

/// The field `key` of a message dict, with a clear error when absent or of the wrong type.
fn field<'py, T: FromPyObject<'py>>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<T> {
    let ty: String = d
        .get_item("type")?
        .map(|t| t.extract())
        .transpose()?
        .unwrap_or_default();
    d.get_item(key)?
        .ok_or_else(|| value_error(format!("a {ty} message needs the field `{key}`")))?
        .extract()
        .map_err(|e| value_error(format!("{ty}.{key}: {e}")))
}

/// A message dict as a `Message`.
pub fn message_of(d: &Bound<'_, PyDict>) -> PyResult<Message> {
    let ty: String = field(d, "type")?;
    Ok(match ty.as_str() {
        "Sync" => Message::Sync {
            cycle: field(d, "cycle")?,
        },
        "TaskSelect" => Message::TaskSelect {
            robot: field(d, "robot")?,
            ground: field(d, "ground")?,
        },
        "JointSensor" => Message::JointSensor {
            joint: field(d, "joint")?,
            angle: field(d, "angle")?,
            velocity: field(d, "velocity")?,
        },
        "BasePose" => Message::BasePose {
            z: field(d, "z")?,
            pitch: field(d, "pitch")?,
        },
        "BaseVelocity" => Message::BaseVelocity {
            vx: field(d, "vx")?,
            vz: field(d, "vz")?,
        },
        "BaseRate" => Message::BaseRate {
            pitch_rate: field(d, "pitch_rate")?,
        },
        "Command" => Message::Command {
            joint: field(d, "joint")?,
            effort: field(d, "effort")?,
            cycle: field(d, "cycle")?,
        },
        "Heartbeat" => Message::Heartbeat {
            node: field(d, "node")?,
            state: field::<u8>(d, "state")?.into(),
            counter: field(d, "counter")?,
        },
        "Status" => Message::Status {
            state: field::<u8>(d, "state")?.into(),
            fault: field::<u8>(d, "fault")?.into(),
            detail: field(d, "detail")?,
            cycle: field(d, "cycle")?,
            faults: field(d, "faults")?,
        },
        "GroundEstimate" => Message::GroundEstimate {
            ground: field(d, "ground")?,
            cycle: field(d, "cycle")?,
        },
        other => return Err(value_error(format!("`{other}` is not a message type"))),
    })
}

/// A CAN frame as Python receives it: (11-bit id, data).
pub type FrameTuple<'py> = (u16, Bound<'py, PyBytes>);

fn frame_tuple<'py>(py: Python<'py>, msg: &Message) -> PyResult<FrameTuple<'py>> {
    let f = encode_can(msg)
        .ok_or_else(|| value_error(format!("{msg:?} does not fit the CAN id map")))?;
    Ok((f.id(), PyBytes::new(py, f.data())))
}

fn decoded(can_id: u32, data: &[u8]) -> PyResult<Message> {
    let id = u16::try_from(can_id)
        .ok()
        .filter(|&i| i <= 0x7FF)
        .ok_or_else(|| value_error(format!("CAN id {can_id:#x} is not an 11-bit id")))?;
    let frame = CanFrame::new(id, data).ok_or_else(|| {
        value_error(format!(
            "{} data bytes: a CAN 2.0 frame holds 8",
            data.len()
        ))
    })?;
    decode_can(&frame).map_err(|e| value_error(format!("frame {id:03X}: {e:?}")))
}

/// The message `msg` (a dict) as a CAN frame: (id, data).
#[pyfunction(name = "encode_can")]
pub fn py_encode_can<'py>(py: Python<'py>, msg: &Bound<'py, PyDict>) -> PyResult<FrameTuple<'py>> {
    frame_tuple(py, &message_of(msg)?)
}

/// The CAN frame (`can_id`, `data`) as a message dict; `ValueError` if it is not one of the
/// protocol's (with the runtime's reason: `UnknownId`, `BadLength`, …).
#[pyfunction(name = "decode_can")]
pub fn py_decode_can<'py>(
    py: Python<'py>,
    can_id: u32,
    data: &[u8],
) -> PyResult<Bound<'py, PyDict>> {
    message_dict(py, &decoded(can_id, data)?)
}

type Ctl<'a> = RuntimeController<'a>;

self_cell::self_cell!(
    /// A blob's bytes and the controller that borrows them.
    struct ControllerCell {
        owner: Vec<u8>,
        #[not_covariant]
        dependent: Ctl,
    }
);

/// The runtime's controller (sans-IO, on the caller's clock in µs): feed it the frames the
/// bus delivers, send what `poll` returns.
#[pyclass(module = "strider._strider", unsendable)]
pub struct Controller {
    cell: ControllerCell,
}

#[pymethods]
impl Controller {
    #[new]
    // Python's keyword arguments, one per controller setting.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (path, tick="sensor-set", set_wait_us=None, sensor_timeout_us=None, hold_periods=None, extrapolate_held=None, command_repeat=None, safe_damping=0.0, now_us=0))]
    fn new(
        path: PathBuf,
        tick: &str,
        set_wait_us: Option<u64>,
        sensor_timeout_us: Option<u64>,
        hold_periods: Option<u32>,
        extrapolate_held: Option<bool>,
        command_repeat: Option<u8>,
        safe_damping: f32,
        now_us: u64,
    ) -> PyResult<Self> {
        let most = strider_runtime::controller::MAX_COMMAND_REPEAT;
        if let Some(n) = command_repeat.filter(|n| !(1..=most).contains(n)) {
            return Err(value_error(format!(
                "command_repeat {n}: expected 1 to {most}"
            )));
        }
        let tick = match tick {
            "sensor-set" => TickMode::SensorSet,
            "timer" => TickMode::Timer,
            other => {
                return Err(value_error(format!(
                    "tick `{other}`: expected `sensor-set` or `timer`"
                )))
            }
        };
        let bytes = std::fs::read(&path).map_err(|e| {
            pyo3::exceptions::PyIOError::new_err(format!("cannot read {}: {e}", path.display()))
        })?;
        let cell = ControllerCell::try_new(bytes, |b| {
            let policy = BlobPolicy::from_bytes(b).map_err(|e| {
                value_error(format!("{}: invalid policy blob: {e}", path.display()))
            })?;
            let mut cfg = ControllerConfig::for_period(policy.manifest.control_period_us);
            cfg.tick = tick;
            cfg.safe_damping = safe_damping;
            if let Some(us) = set_wait_us {
                cfg.set_wait_us = us;
            }
            if let Some(us) = sensor_timeout_us {
                cfg.sensor_timeout_us = us;
            }
            if let Some(n) = hold_periods {
                cfg.hold_periods = n;
            }
            if let Some(on) = extrapolate_held {
                cfg.extrapolate_held = on;
            }
            if let Some(n) = command_repeat {
                cfg.command_repeat = n;
            }
            Ok::<_, PyErr>(RuntimeController::new(policy, cfg, now_us))
        })?;
        Ok(Controller { cell })
    }

    /// Hands the controller a frame received at `now_us`. Returns whether it was one of
    /// the protocol's; a frame that is not (another node's) is left alone.
    fn on_frame(&mut self, can_id: u32, data: &[u8], now_us: u64) -> bool {
        match decoded(can_id, data) {
            Ok(msg) => {
                self.cell
                    .with_dependent_mut(|_, c| c.on_message(msg, now_us));
                true
            }
            Err(_) => false,
        }
    }

    /// Every frame due at `now_us` (commands after a tick, status, heartbeats), in order.
    fn poll<'py>(&mut self, py: Python<'py>, now_us: u64) -> PyResult<Vec<FrameTuple<'py>>> {
        let mut out = Vec::new();
        while let Some(msg) = self.cell.with_dependent_mut(|_, c| c.poll(now_us)) {
            if encode_can(&msg).is_some() {
                out.push(frame_tuple(py, &msg)?);
            }
        }
        Ok(out)
    }

    /// When `poll` next has something to do, µs.
    fn poll_at(&self) -> u64 {
        self.cell.with_dependent(|_, c| c.poll_at())
    }

    /// The controller's state code (1 Ready, 2 Running, 3 SafeStop, 4 Degraded).
    #[getter]
    fn state(&self) -> u8 {
        self.cell.with_dependent(|_, c| c.state().into())
    }

    /// The counters (ticks, policy_ticks, stale, faults, …) as a dict.
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.cell.with_dependent(|_, c| c.counters());
        let d = PyDict::new(py);
        for (name, value) in c.named() {
            d.set_item(name, value)?;
        }
        Ok(d)
    }
}
