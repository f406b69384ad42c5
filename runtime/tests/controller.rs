//! A full controller scenario: task select, sensors, commands at the fixed rate, a sensor
//! dropout into the safe state with a fault frame, and recovery.

mod common;

use strider_runtime::blob::{ModelKind, Policy};
use strider_runtime::controller::{source, Controller, ControllerConfig};
use strider_runtime::protocol::{decode_can, encode_can, FaultCode, Message, NodeState};

const PERIOD: u64 = 8000;

fn sensors(c: &mut Controller, now: u64, skip_joint: Option<u8>) {
    for j in 0..3u8 {
        if Some(j) != skip_joint {
            c.on_message(
                Message::JointSensor {
                    joint: j,
                    angle: -0.1 * j as f32,
                    velocity: 0.3,
                },
                now,
            );
        }
    }
    c.on_message(
        Message::BasePose {
            z: 1.24,
            pitch: 0.01,
        },
        now,
    );
    c.on_message(Message::BaseVelocity { vx: 0.2, vz: -0.1 }, now);
    c.on_message(Message::BaseRate { pitch_rate: 0.05 }, now);
}

fn drain(c: &mut Controller, now: u64) -> Vec<Message> {
    let mut out = Vec::new();
    while let Some(m) = c.poll(now) {
        // Every outgoing message also survives the CAN encoding.
        let back = decode_can(&encode_can(&m).expect("fits a frame")).expect("decodes");
        assert_eq!(format!("{back:?}"), format!("{m:?}"));
        out.push(m);
    }
    out
}

/// The efforts of the commands in `out`, each command once (its copies skipped, as a robot
/// skips them: same joint, same cycle).
fn commands(out: &[Message]) -> Vec<f32> {
    let mut seen = Vec::new();
    out.iter()
        .filter_map(|m| match *m {
            Message::Command {
                joint,
                effort,
                cycle,
            } if !seen.contains(&(joint, cycle)) => {
                seen.push((joint, cycle));
                Some(effort)
            }
            _ => None,
        })
        .collect()
}

/// Every command frame's effort in `out`, copies included.
fn all_efforts(out: &[Message]) -> Vec<f32> {
    out.iter()
        .filter_map(|m| match m {
            Message::Command { effort, .. } => Some(*effort),
            _ => None,
        })
        .collect()
}

#[test]
fn scenario_task_sensors_dropout_and_recovery() {
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 21);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut cfg = ControllerConfig::for_period(PERIOD as u32);
    cfg.heartbeat_us = 0;
    assert_eq!(cfg.sensor_timeout_us, 12_000, "1.5 periods");
    let mut c = Controller::new(p, cfg, 0);

    // Booting: no task yet → zero commands, still Ready, no fault.
    sensors(&mut c, 0, None);
    let out = drain(&mut c, 0);
    assert_eq!(commands(&out), vec![0.0; 3]);
    assert_eq!(c.state(), NodeState::Ready);
    assert_eq!(c.counters().faults, 0);

    // Task select; sensors each period; commands every period from the policy.
    c.on_message(
        Message::TaskSelect {
            robot: 2,
            ground: 1,
        },
        1000,
    );
    let mut t = PERIOD;
    let mut running_efforts = Vec::new();
    for _ in 0..10 {
        sensors(&mut c, t - 500, None);
        let out = drain(&mut c, t);
        let cmds = commands(&out);
        assert_eq!(cmds.len(), 3, "one command per joint per tick");
        running_efforts.push(cmds);
        assert_eq!(c.state(), NodeState::Running);
        // Nothing more until the next period.
        assert!(drain(&mut c, t + PERIOD / 2).is_empty());
        t += PERIOD;
    }
    assert!(
        running_efforts.iter().any(|e| e.iter().any(|&x| x != 0.0)),
        "the policy acts"
    );
    assert_eq!(c.poll_at(), t);

    // Joint 1 drops out: its last frame is at t - 500 - PERIOD... find the first tick where
    // it is older than the timeout; the fault must come within one period after that.
    // Until then its last reading is held: Degraded, reported once, with joint 1's bit.
    let last_j1 = t - PERIOD - 500;
    let mut fault_at = None;
    let mut degraded = Vec::new();
    for _ in 0..6 {
        sensors(&mut c, t - 500, Some(1));
        let out = drain(&mut c, t);
        let statuses: Vec<_> = out
            .iter()
            .filter_map(|m| match *m {
                Message::Status {
                    state,
                    fault,
                    detail,
                    ..
                } => Some((state, fault, detail)),
                _ => None,
            })
            .collect();
        if statuses.contains(&(NodeState::Degraded, FaultCode::SensorHeld, 0b10)) {
            degraded.push(t);
        }
        if let Some(&status) = statuses.iter().find(|s| s.0 != NodeState::Degraded) {
            assert_eq!(status, (NodeState::SafeStop, FaultCode::SensorTimeout, 1));
            assert_eq!(degraded.len(), 1, "Degraded first, reported once");
            fault_at = Some(t);
            assert_eq!(commands(&out), vec![0.0; 3], "safe state: zero torque");
            break;
        }
        t += PERIOD;
    }
    let fault_at = fault_at.expect("a fault frame");
    let window = 12_000 + cfg.hold_periods as u64 * PERIOD;
    assert!(
        fault_at - last_j1 > window && fault_at - last_j1 <= window + PERIOD,
        "within one period after the timeout and the hold"
    );
    assert_eq!(c.counters().faults, 1);
    assert!(c.counters().stale >= 1);

    // Still faulted on the next tick: zero commands, no duplicate fault.
    t += PERIOD;
    sensors(&mut c, t - 500, Some(1));
    let out = drain(&mut c, t);
    assert_eq!(commands(&out), vec![0.0; 3]);
    assert_eq!(c.counters().faults, 1);

    // Recovery: fresh joint 1 again.
    t += PERIOD;
    sensors(&mut c, t - 500, None);
    let out = drain(&mut c, t);
    assert!(out.iter().any(|m| matches!(
        m,
        Message::Status {
            state: NodeState::Running,
            fault: FaultCode::None,
            ..
        }
    )));
    assert_eq!(c.state(), NodeState::Running);
    assert_eq!(commands(&out).len(), 3);
}

#[test]
fn bad_values_unknown_tasks_and_overruns() {
    let r = common::random_policy(ModelKind::MlpEmbedding, 3, 0, 0, &[8], 4, false, 22);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut cfg = ControllerConfig::for_period(PERIOD as u32);
    cfg.heartbeat_us = 0;
    cfg.safe_damping = 0.5;
    let mut c = Controller::new(p, cfg, 0);
    c.on_message(
        Message::TaskSelect {
            robot: 99,
            ground: 0,
        },
        0,
    );
    sensors(&mut c, 0, None);
    let out = drain(&mut c, 0);
    assert!(out.iter().any(|m| matches!(
        m,
        Message::Status {
            fault: FaultCode::UnknownTask,
            ..
        }
    )));
    // Damping safe state: effort = -0.5 × velocity 0.3.
    assert_eq!(commands(&out), vec![-0.15; 3]);

    c.on_message(
        Message::TaskSelect {
            robot: 1,
            ground: 2,
        },
        100,
    );
    sensors(&mut c, PERIOD, None);
    drain(&mut c, PERIOD);
    assert_eq!(c.state(), NodeState::Running);
    // A NaN velocity.
    sensors(&mut c, 2 * PERIOD, None);
    c.on_message(
        Message::BaseVelocity {
            vx: f32::NAN,
            vz: 0.0,
        },
        2 * PERIOD,
    );
    let out = drain(&mut c, 2 * PERIOD);
    assert!(
        out.iter().any(|m| matches!(
            m,
            Message::Status {
                fault: FaultCode::SensorNonFinite,
                detail: source::BASE_VELOCITY,
                ..
            }
        )),
        "{out:?}"
    );
    // An implausible angle.
    sensors(&mut c, 3 * PERIOD, None);
    c.on_message(
        Message::JointSensor {
            joint: 0,
            angle: 50.0,
            velocity: 0.0,
        },
        3 * PERIOD,
    );
    let out = drain(&mut c, 3 * PERIOD);
    assert!(
        out.iter().any(|m| matches!(
            m,
            Message::Status {
                fault: FaultCode::SensorOutOfRange,
                detail: 0,
                ..
            }
        )),
        "{out:?}"
    );
    // Three periods missed: counted, skipped, one tick run.
    sensors(&mut c, 7 * PERIOD, None);
    let out = drain(&mut c, 7 * PERIOD + 10);
    assert_eq!(commands(&out).len(), 3);
    assert_eq!(c.counters().overruns, 3);
}

#[test]
fn sensor_set_mode_ticks_on_complete_sets_and_tolerates_one_lost_frame() {
    use strider_runtime::controller::TickMode;
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 22);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut cfg = ControllerConfig::for_period(PERIOD as u32);
    cfg.heartbeat_us = 0;
    cfg.tick = TickMode::SensorSet;
    let mut c = Controller::new(p, cfg, 0);
    c.on_message(
        Message::TaskSelect {
            robot: 0,
            ground: 0,
        },
        0,
    );
    // Nothing is due at boot; the first complete set ticks at once, at any phase.
    assert!(drain(&mut c, 0).is_empty());
    assert_eq!(c.poll_at(), 2 * PERIOD, "the silence fallback");
    let t = 3_100;
    sensors(&mut c, t, None);
    assert_eq!(c.poll_at(), t, "a complete set makes the tick due now");
    let out = drain(&mut c, t);
    assert_eq!(commands(&out).len(), 3);
    assert_eq!(c.state(), NodeState::Running);
    // Nothing more is due until a new set or the silence fallback (1.5 periods).
    assert!(drain(&mut c, t + PERIOD - 1).is_empty());

    // One joint frame lost: the tick waits a quarter period after the set's first frame,
    // then runs on the held one-period-old reading: Degraded, no fault.
    let t2 = t + PERIOD;
    let incomplete = c.counters().incomplete_ticks;
    sensors(&mut c, t2, Some(1));
    assert_eq!(c.poll_at(), t2 + PERIOD / 4);
    assert!(drain(&mut c, t2 + PERIOD / 4 - 1).is_empty());
    let out = drain(&mut c, t2 + PERIOD / 4);
    assert_eq!(commands(&out).len(), 3);
    assert_eq!(c.state(), NodeState::Degraded);
    assert_eq!(c.held(), 0b10);
    assert_eq!(c.counters().incomplete_ticks, incomplete + 1);
    assert_eq!(c.counters().faults, 0);
    assert_eq!(c.counters().degraded_ticks, 1);

    // Silence: the fallback tick 2 periods later finds stale readings → safe state.
    let t3 = t2 + PERIOD / 4 + 2 * PERIOD;
    assert_eq!(c.poll_at(), t3);
    let out = drain(&mut c, t3);
    assert_eq!(commands(&out), vec![0.0; 3]);
    assert_eq!(c.state(), NodeState::SafeStop);
    assert_eq!(c.fault().0, FaultCode::SensorTimeout);

    // A complete set again: back to Running at once.
    let t4 = t3 + 1_000;
    sensors(&mut c, t4, None);
    drain(&mut c, t4);
    assert_eq!(c.state(), NodeState::Running);
    assert_eq!(c.counters().faults, 1);
}

/// A sensor-set controller holding missing readings for `hold` periods, after three
/// complete sets; and when the next set is due.
fn running_on_sets(blob: &[u8], hold: u32) -> (Controller<'_>, u64) {
    let p = Policy::from_bytes(blob).expect("valid");
    let mut cfg = ControllerConfig::for_period(PERIOD as u32);
    cfg.heartbeat_us = 0;
    cfg.tick = strider_runtime::controller::TickMode::SensorSet;
    cfg.hold_periods = hold;
    let mut c = Controller::new(p, cfg, 0);
    c.on_message(
        Message::TaskSelect {
            robot: 1,
            ground: 0,
        },
        0,
    );
    let mut t = 1_000;
    for _ in 0..3 {
        sensors(&mut c, t, None);
        drain(&mut c, t);
        t += PERIOD;
    }
    assert_eq!(c.state(), NodeState::Running);
    (c, t)
}

/// A joint that stops for good: its last reading is held (Degraded, the policy still
/// acting) for `hold_periods` periods past the sensor timeout, then the safe state — at
/// most 1.5 periods after the hold window, as the sensor timeout alone gives with no hold.
#[test]
fn a_sensor_that_stops_is_held_for_the_hold_window_then_stops_the_robot() {
    for hold in 0..=3u32 {
        let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 23);
        let (mut c, mut t) = running_on_sets(&r.blob, hold);
        assert_eq!(c.state(), NodeState::Running);
        // Joint 2's last frame was at t - PERIOD; from now on it is missing.
        let stopped = t;
        let mut safe_at = None;
        for _ in 0..(hold + 4) {
            sensors(&mut c, t, Some(2));
            let tick = c.poll_at();
            let out = drain(&mut c, tick);
            assert_eq!(commands(&out).len(), 3);
            assert!(commands(&out)
                .iter()
                .all(|e| e.is_finite() && e.abs() <= 1.0));
            if c.state() == NodeState::SafeStop {
                assert_eq!(c.fault(), (FaultCode::SensorTimeout, 2));
                assert_eq!(commands(&out), vec![0.0; 3], "zero torque");
                safe_at = Some(tick);
                break;
            }
            assert_eq!(c.state(), NodeState::Degraded, "hold {hold}");
            assert_eq!(c.held(), 0b100);
            t += PERIOD;
        }
        let safe_at = safe_at.unwrap_or_else(|| panic!("hold {hold}: never stopped"));
        let after_window = safe_at as i64 - (stopped + hold as u64 * PERIOD) as i64;
        assert!(
            after_window > 0 && after_window <= (PERIOD * 3 / 2) as i64,
            "hold {hold}: safe stop {after_window} µs after the hold window"
        );
        assert_eq!(c.counters().faults, 1);
        assert_eq!(c.counters().degraded_ticks, hold + 1);
    }
}

/// Every sensor stops at once (the robot went silent): held readings, then the safe state
/// at most 1.5 periods after the hold window, whatever the hold.
#[test]
fn silence_is_held_for_the_hold_window_then_stops_the_robot() {
    for hold in 0..=3u32 {
        let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 24);
        let (mut c, t) = running_on_sets(&r.blob, hold);
        let stopped = t; // the first set that does not come
        let mut safe_at = None;
        for _ in 0..(hold + 4) {
            let tick = c.poll_at();
            let out = drain(&mut c, tick);
            assert_eq!(commands(&out).len(), 3);
            if c.state() == NodeState::SafeStop {
                assert_eq!(commands(&out), vec![0.0; 3]);
                safe_at = Some(tick);
                break;
            }
            assert_eq!(c.state(), NodeState::Degraded, "hold {hold}");
        }
        let safe_at = safe_at.unwrap_or_else(|| panic!("hold {hold}: never stopped"));
        let after_window = safe_at as i64 - (stopped + hold as u64 * PERIOD) as i64;
        assert!(
            after_window > 0 && after_window <= (PERIOD * 3 / 2) as i64,
            "hold {hold}: safe stop {after_window} µs after the hold window"
        );
    }
}

/// With `extrapolate_held`, a lost joint frame is the previous reading advanced by its
/// velocity over the reading's age (one period here): the tick acts on exactly that
/// observation; without it, on the reading as it was.
#[test]
fn held_readings_are_extrapolated_by_their_rates_when_asked() {
    use strider_runtime::graph::assemble_observation;
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 25);
    let efforts = |extrapolate: bool| {
        let p = Policy::from_bytes(&r.blob).expect("valid");
        let mut cfg = ControllerConfig::for_period(PERIOD as u32);
        cfg.heartbeat_us = 0;
        cfg.tick = strider_runtime::controller::TickMode::SensorSet;
        cfg.extrapolate_held = extrapolate;
        let mut c = Controller::new(p, cfg, 0);
        c.on_message(
            Message::TaskSelect {
                robot: 1,
                ground: 0,
            },
            0,
        );
        let t = 1_000;
        sensors(&mut c, t, None);
        drain(&mut c, t);
        // Joint 0's frame is lost from the next set: the tick runs a quarter period later.
        sensors(&mut c, t + PERIOD, Some(0));
        let out = drain(&mut c, t + PERIOD + PERIOD / 4);
        assert_eq!(c.state(), NodeState::Degraded);
        let got = commands(&out);
        // The same forward pass on the observation the tick should have assembled.
        let age = PERIOD as f32 * 1e-6;
        let q0 = if extrapolate { 0.0 + 0.3 * age } else { 0.0 };
        let mut obs = [0.0f32; 11];
        let n = assemble_observation(
            [1.24, 0.01, 0.2, -0.1, 0.05],
            &[q0, -0.1, -0.2],
            &[0.3; 3],
            &mut obs,
        );
        assert_eq!(n, Some(11));
        let mut want = [0.0f32; 3];
        c.evaluate(&obs, 1, 0, &mut want).expect("runs");
        assert_eq!(got, want.to_vec(), "extrapolate {extrapolate}");
        got
    };
    assert_ne!(
        efforts(true),
        efforts(false),
        "the extrapolation changed the observation"
    );
}

/// `command_repeat` sends each tick's commands that many times, joint after joint, with the
/// same efforts; values outside 1..=MAX_COMMAND_REPEAT are clamped into it.
#[test]
fn commands_are_repeated_as_configured() {
    use strider_runtime::controller::MAX_COMMAND_REPEAT;
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 26);
    for (repeat, copies) in [
        (0u8, 1usize),
        (1, 1),
        (2, 2),
        (3, 3),
        (200, MAX_COMMAND_REPEAT as usize),
    ] {
        let p = Policy::from_bytes(&r.blob).expect("valid");
        let mut cfg = ControllerConfig::for_period(PERIOD as u32);
        cfg.heartbeat_us = 100_000;
        cfg.command_repeat = repeat;
        let mut c = Controller::new(p, cfg, 0);
        c.on_message(
            Message::TaskSelect {
                robot: 0,
                ground: 0,
            },
            0,
        );
        sensors(&mut c, 0, None);
        let out = drain(&mut c, 0);
        let joints: Vec<u8> = out
            .iter()
            .filter_map(|m| match m {
                Message::Command { joint, .. } => Some(*joint),
                _ => None,
            })
            .collect();
        let order: Vec<u8> = (0..copies).flat_map(|_| 0..3u8).collect();
        assert_eq!(joints, order, "repeat {repeat}");
        let e = all_efforts(&out);
        assert!(e.chunks(3).all(|c| c == &e[..3]), "repeat {repeat}: {e:?}");
        assert_eq!(commands(&out), e[..3].to_vec(), "copies are skipped");
        // The status and heartbeat still fit beside the copies.
        assert!(out.iter().any(|m| matches!(m, Message::Heartbeat { .. })));
    }
}

/// A task whose ground is `GROUND_ESTIMATE`: with an estimator, the controller names the
/// ground itself (a GroundEstimate frame before the tick's commands, again whenever it
/// changes) and acts as the policy does on that ground, its window fed with the
/// observations and its own previous commands; without one it runs on the blob's `any`
/// ground row, and without either the task is unknown.
#[test]
fn a_task_without_ground_runs_on_the_estimate() {
    use strider_runtime::estimator::GroundWindow;
    use strider_runtime::model::{forward, Workspace};
    use strider_runtime::protocol::GROUND_ESTIMATE;
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 31);
    let task = Message::TaskSelect {
        robot: 1,
        ground: GROUND_ESTIMATE,
    };
    let mut cfg = ControllerConfig::for_period(PERIOD as u32);
    cfg.heartbeat_us = 0;

    // No estimator: unknown task, the safe state.
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut c = Controller::new(p, cfg, 0);
    c.on_message(task, 0);
    sensors(&mut c, 100, None);
    let out = drain(&mut c, 200);
    assert_eq!(commands(&out), vec![0.0; 3]);
    assert_eq!(c.fault().0, FaultCode::UnknownTask);

    // No estimator but a row for a ground the policy is not told: the policy on that row.
    let named = r.with_ground_named(2, strider_runtime::blob::ANY_ROW);
    let p = Policy::from_bytes(&named).expect("valid");
    let mut c = Controller::new(p.clone(), cfg, 0);
    c.on_message(task, 0);
    sensors(&mut c, 100, None);
    let out = drain(&mut c, 200);
    assert_eq!(c.state(), NodeState::Running);
    let told = |ground: u16| {
        let mut c = Controller::new(p.clone(), cfg, 0);
        c.on_message(Message::TaskSelect { robot: 1, ground }, 0);
        sensors(&mut c, 100, None);
        commands(&drain(&mut c, 200))
    };
    assert_eq!(commands(&out), told(2));
    assert_ne!(told(2), told(0), "the rows differ");

    let e = r.with_estimator(3, &[8], 4);
    let p = Policy::from_bytes(&e.blob).expect("valid");
    let mut c = Controller::new(p.clone(), cfg, 0);
    let (mut window, mut ws) = (GroundWindow::new(), Workspace::new());
    let mut prev = [0.0f32; 3];
    let mut last_estimate = None;
    c.on_message(task, 0);
    let mut t = 0;
    for k in 0..12 {
        let angle = 0.05 * k as f32;
        for j in 0..3u8 {
            let m = Message::JointSensor {
                joint: j,
                angle: angle - 0.1 * j as f32,
                velocity: 0.3 - 0.1 * k as f32,
            };
            c.on_message(m, t + 100);
        }
        c.on_message(
            Message::BasePose {
                z: 1.2,
                pitch: angle,
            },
            t + 100,
        );
        c.on_message(Message::BaseVelocity { vx: 0.2, vz: -0.1 }, t + 100);
        c.on_message(Message::BaseRate { pitch_rate: 0.05 }, t + 100);
        let out = drain(&mut c, t + 200);
        assert_eq!(c.state(), NodeState::Running, "tick {k}");
        // What the controller saw: [z, pitch, q…, vx, vz, ω, q̇…].
        let v = 0.3 - 0.1 * k as f32;
        let obs = [
            1.2,
            angle,
            angle,
            angle - 0.1,
            angle - 0.2,
            0.2,
            -0.1,
            0.05,
            v,
            v,
            v,
        ];
        window.push(&p, &obs, &prev).expect("push");
        let ground = window.estimate(&p, 1).expect("estimate");
        let mut want = [0.0f32; 3];
        forward(&p, &mut ws, &obs, 1, ground, &mut want).expect("forward");
        assert_eq!(commands(&out), want.to_vec(), "tick {k}");
        assert_eq!(c.estimated_ground(), Some(ground));
        let announced: Vec<u16> = out
            .iter()
            .filter_map(|m| match *m {
                Message::GroundEstimate { ground, .. } => Some(ground),
                _ => None,
            })
            .collect();
        let changed = last_estimate != Some(ground);
        assert_eq!(
            announced,
            if changed { vec![ground] } else { vec![] },
            "tick {k}"
        );
        if changed {
            assert!(
                matches!(out[0], Message::GroundEstimate { .. }),
                "before the commands"
            );
        }
        last_estimate = Some(ground);
        prev = want;
        t += PERIOD;
    }
}

/// With `ground_blend_cycles` K, a TaskSelect naming another ground eases the policy's
/// ground row in: the next K ticks act as the policy on `w × e_old + (1 − w) × e_new`
/// with w = K/(K+1), …, 1/(K+1), the tick after on the new row alone; K = 0 switches at once.
#[test]
fn a_change_of_ground_is_eased_in_over_the_configured_cycles() {
    use strider_runtime::model::{forward, forward_blended, GroundRow, Workspace};
    let r = common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 33);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    // What the controller sees from `sensors`: [z, pitch, q…, vx, vz, ω, q̇…].
    let obs = [1.24, 0.01, 0.0, -0.1, -0.2, 0.2, -0.1, 0.05, 0.3, 0.3, 0.3];
    let reference = |row: GroundRow| {
        let mut a = [0.0f32; 3];
        forward_blended(&p, &mut Workspace::new(), &obs, 1, row, &mut a).expect("runs");
        a.to_vec()
    };
    for cycles in [0u16, 1, 3] {
        let mut cfg = ControllerConfig::for_period(PERIOD as u32);
        cfg.heartbeat_us = 0;
        cfg.ground_blend_cycles = cycles;
        let mut c = Controller::new(p.clone(), cfg, 0);
        let mut t = PERIOD;
        let mut tick = |c: &mut Controller, ground: u16| {
            c.on_message(Message::TaskSelect { robot: 1, ground }, t - 1000);
            sensors(c, t - 500, None);
            let out = commands(&drain(c, t));
            t += PERIOD;
            out
        };
        // The first task's ground is not eased in: there was none before it.
        assert_eq!(
            tick(&mut c, 0),
            reference(GroundRow::One(0)),
            "K = {cycles}"
        );
        assert_eq!(tick(&mut c, 0), reference(GroundRow::One(0)));
        for k in 0..cycles {
            let weight = (cycles - k) as f32 / (cycles as f32 + 1.0);
            let want = reference(GroundRow::Blend {
                from: 0,
                to: 2,
                weight,
            });
            assert_eq!(
                tick(&mut c, 2),
                want,
                "K = {cycles}, cycle {k} of the blend"
            );
        }
        assert_eq!(
            tick(&mut c, 2),
            reference(GroundRow::One(2)),
            "K = {cycles}"
        );
        assert_eq!(tick(&mut c, 2), reference(GroundRow::One(2)));
    }
    // The blend is a real mix: between the rows, equal to neither.
    let mut ws = Workspace::new();
    let (mut a0, mut a2) = ([0.0f32; 3], [0.0f32; 3]);
    forward(&p, &mut ws, &obs, 1, 0, &mut a0).expect("runs");
    forward(&p, &mut ws, &obs, 1, 2, &mut a2).expect("runs");
    let half = reference(GroundRow::Blend {
        from: 0,
        to: 2,
        weight: 0.5,
    });
    assert_ne!(half, a0.to_vec());
    assert_ne!(half, a2.to_vec());
}
