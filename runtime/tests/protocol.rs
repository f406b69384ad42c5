//! Both encodings of every message round-trip bit-exactly; decoders reject what they must.

use strider_runtime::protocol::*;

fn all_messages() -> Vec<Message> {
    vec![
        Message::Sync { cycle: 65535 },
        Message::TaskSelect {
            robot: 19,
            ground: 3,
        },
        Message::JointSensor {
            joint: 2,
            angle: -0.123_456_79,
            velocity: 9.99,
        },
        Message::JointSensor {
            joint: 15,
            angle: f32::MIN_POSITIVE,
            velocity: -0.0,
        },
        Message::BasePose {
            z: 1.25,
            pitch: -0.19,
        },
        Message::BaseVelocity { vx: 3.5, vz: -1.0 },
        Message::BaseRate { pitch_rate: 0.5 },
        Message::Command {
            joint: 0,
            effort: -1.0,
            cycle: 7,
        },
        Message::Heartbeat {
            node: 127,
            state: NodeState::Running,
            counter: 255,
        },
        Message::Status {
            state: NodeState::SafeStop,
            fault: FaultCode::SensorTimeout,
            detail: 0x100,
            cycle: 9,
            faults: 2,
        },
        Message::Status {
            state: NodeState::Unknown(9),
            fault: FaultCode::Unknown(77),
            detail: 0,
            cycle: 0,
            faults: 0,
        },
    ]
}

fn bits(m: &Message) -> String {
    // Debug of f32 prints shortest round-trip; compare bits via the serial encoding instead.
    let mut b = [0u8; MAX_SERIAL_FRAME];
    let n = encode_serial(m, &mut b).expect("encode");
    format!("{:?}", &b[..n])
}

#[test]
fn can_round_trip() {
    for m in all_messages() {
        let f = encode_can(&m).expect("fits");
        assert!(f.data().len() <= 8);
        let back = decode_can(&f).expect("decodes");
        assert_eq!(bits(&back), bits(&m), "{m:?}");
    }
    assert!(encode_can(&Message::JointSensor {
        joint: 16,
        angle: 0.0,
        velocity: 0.0
    })
    .is_none());
    assert!(encode_can(&Message::Heartbeat {
        node: 128,
        state: NodeState::Ready,
        counter: 0
    })
    .is_none());
}

#[test]
fn serial_round_trip_and_streaming() {
    let mut stream = Vec::new();
    for m in all_messages() {
        let mut b = [0u8; MAX_SERIAL_FRAME];
        let n = encode_serial(&m, &mut b).expect("encode");
        assert_eq!(b[n - 1], 0, "delimiter");
        assert!(!b[..n - 1].contains(&0), "COBS leaves no zero inside");
        assert_eq!(decode_serial(&b[..n - 1]).expect("decode"), m);
        stream.extend_from_slice(&b[..n]);
    }
    let mut dec = SerialDecoder::new();
    let got: Vec<Message> = stream
        .iter()
        .filter_map(|&x| dec.feed(x))
        .map(|r| r.expect("frame"))
        .collect();
    assert_eq!(got, all_messages());
}

#[test]
fn can_decoder_rejects_unknown_ids_and_lengths() {
    assert_eq!(
        decode_can(&CanFrame::new(0x555, &[1, 2]).expect("frame")),
        Err(FrameError::UnknownId(0x555))
    );
    assert_eq!(
        decode_can(&CanFrame::new(ID_BASE_POSE, &[0; 7]).expect("frame")),
        Err(FrameError::BadLength {
            id: ID_BASE_POSE,
            len: 7
        })
    );
    assert!(CanFrame::new(0x800, &[]).is_none(), "not an 11-bit id");
    assert!(CanFrame::new(0x100, &[0; 9]).is_none(), "more than 8 bytes");
    use embedded_can::{ExtendedId, Frame};
    assert!(<CanFrame as Frame>::new(ExtendedId::new(0x1234).expect("id"), &[]).is_none());
}

#[test]
fn serial_decoder_rejects_corruption_and_resynchronises() {
    let m = Message::BasePose { z: 1.2, pitch: 0.1 };
    let mut b = [0u8; MAX_SERIAL_FRAME];
    let n = encode_serial(&m, &mut b).expect("encode");
    let mut dec = SerialDecoder::new();
    // A corrupted frame, then a good one.
    let mut bad = b[..n].to_vec();
    bad[3] ^= 0x10;
    let mut results = Vec::new();
    for &x in bad.iter().chain(&b[..n]) {
        if let Some(r) = dec.feed(x) {
            results.push(r);
        }
    }
    assert!(results[0].is_err());
    assert_eq!(results[1], Ok(m));
    // An over-long frame is reported once, then decoding resumes.
    let mut dec = SerialDecoder::new();
    let mut out = Vec::new();
    for _ in 0..100 {
        if let Some(r) = dec.feed(7) {
            out.push(r);
        }
    }
    out.extend(dec.feed(0));
    for &x in &b[..n] {
        out.extend(dec.feed(x));
    }
    assert_eq!(out, vec![Err(FrameError::TooLong), Ok(m)]);
}
