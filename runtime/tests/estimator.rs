//! The ground estimator of a version-5 blob: its encoding, its window (records oldest
//! first, normalised as the forward pass normalises, zero before they fill), its MLP
//! against an f64 reference, and what it leaves alone (the policy's actions, older
//! versions).

mod common;

use strider_runtime::blob::{BlobError, EncodeError, ModelKind, Policy, Role, MAX_OBS};
use strider_runtime::estimator::{estimator_macs, GroundWindow};
use strider_runtime::model::{forward, probe_for, ForwardError, Workspace, PROBE_CASES};

fn policy(seed: u64) -> common::Random {
    common::random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, seed)
}

#[test]
fn an_estimator_makes_version_5_and_leaves_the_policy_alone() {
    let r = policy(3);
    let e = r.with_estimator(4, &[8], 5);
    let p = Policy::from_bytes(&e.blob).expect("valid");
    let q = Policy::from_bytes(&r.blob).expect("valid");
    assert_eq!(p.format_version(), 5);
    assert_eq!(q.format_version(), 1, "the policy alone is still version 1");
    let spec = p.manifest.estimator.clone().expect("estimator");
    assert_eq!((spec.window, spec.hidden.as_slice()), (4, &[8u16][..]));
    // Input: 4 records of 11 observations and 3 actions, then the 4-wide robot row.
    assert_eq!(p.manifest.estimator_input_len(), 4 * 14 + 4);
    assert_eq!(estimator_macs(&p), 60 * 8 + 8 * 3);
    // Every tensor of the policy reads back the same logical values.
    for (role, rows, cols, values) in &r.tensors {
        let mut got = vec![0.0f32; *rows as usize * *cols as usize];
        assert_eq!(p.logical_values(*role, &mut got), Some(values.len()));
        assert_eq!(&got, values, "{role:?}");
    }
    // The same actions with and without the estimator.
    let (mut ws, mut obs) = (Workspace::new(), [0.0f32; MAX_OBS]);
    for case in 0..PROBE_CASES {
        let (robot, ground, n) = probe_for(&q, case, &mut obs);
        let (mut a, mut b) = ([0.0f32; 3], [0.0f32; 3]);
        forward(&q, &mut ws, &obs[..n], robot, ground, &mut a).expect("forward");
        forward(&p, &mut ws, &obs[..n], robot, ground, &mut b).expect("forward");
        assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "case {case}");
    }
}

#[test]
fn the_window_holds_normalised_records_oldest_first() {
    let r = policy(7);
    let e = r.with_estimator(3, &[8], 1);
    let p = Policy::from_bytes(&e.blob).expect("valid");
    let mut w = GroundWindow::new();
    let width = p.manifest.estimator_input_len();
    let mut input = vec![0.0f32; width];
    let record = |k: usize| -> (Vec<f32>, Vec<f32>) {
        let obs = (0..11).map(|i| (k * 11 + i) as f32 * 0.01 - 0.3).collect();
        let act = (0..3).map(|j| (k + j) as f32 * 0.1 - 0.5).collect();
        (obs, act)
    };
    let (mean, var) = (&r.tensors[0].3, &r.tensors[1].3);
    let normalised = |o: &[f32]| -> Vec<f32> {
        o.iter()
            .enumerate()
            .map(|(i, &x)| ((x - mean[i]) / (var[i] + r.eps).sqrt()).clamp(-r.clip, r.clip))
            .collect()
    };
    for k in 0..5 {
        let (obs, act) = record(k);
        w.push(&p, &obs, &act).expect("push");
        assert_eq!(w.write_input(&p, 1, &mut input), width);
        // Records k−2, k−1, k; zeros where none was pushed yet.
        for slot in 0..3 {
            let at = slot * 14;
            let step = k as isize - 2 + slot as isize;
            let want: Vec<f32> = if step < 0 {
                vec![0.0; 14]
            } else {
                let (o, a) = record(step as usize);
                let mut v = normalised(&o);
                v.extend(a);
                v
            };
            assert_eq!(&input[at..at + 14], &want[..], "step {k}, slot {slot}");
        }
        let robot_row = &r.tensors[2].3[4..8];
        assert_eq!(&input[42..46], robot_row, "then the robot's row");
    }
    w.clear();
    w.write_input(&p, 1, &mut input);
    assert!(input[..42].iter().all(|&v| v == 0.0), "cleared");
}

#[test]
fn the_estimate_is_the_reference_argmax() {
    for (seed, hidden) in [(11u64, vec![]), (12, vec![8u16]), (13, vec![8, 6])] {
        let r = policy(seed);
        let e = r.with_estimator(2, &hidden, seed);
        let p = Policy::from_bytes(&e.blob).expect("valid");
        let mut w = GroundWindow::new();
        let mut input = vec![0.0f32; p.manifest.estimator_input_len()];
        for k in 0..6 {
            let obs: Vec<f32> = (0..11)
                .map(|i| ((k * 7 + i * 3) % 11) as f32 * 0.3 - 1.5)
                .collect();
            w.push(&p, &obs, &[0.2, -0.4, 0.9]).expect("push");
            let robot = (k % 5) as u16;
            let got = w.estimate(&p, robot).expect("estimate");
            w.write_input(&p, robot, &mut input);
            let want = e.reference_logits(&input);
            for (a, b) in w.logits(&p).iter().zip(&want) {
                assert!((*a as f64 - b).abs() < 1e-4, "logits {a} vs {b}");
            }
            let best = (0..want.len()).fold(0, |b, g| if want[g] > want[b] { g } else { b });
            assert_eq!(got as usize, best, "seed {seed}, step {k}");
        }
    }
}

#[test]
fn bad_estimators_and_inputs_are_refused() {
    let r = policy(21);
    // Windows of 0 or more than 16 steps.
    for window in [0u8, 17] {
        let p = Policy::from_bytes(&r.blob).expect("valid");
        let mut m = p.manifest.clone();
        m.estimator = Some(strider_runtime::blob::EstimatorSpec {
            window,
            hidden: heapless::Vec::new(),
            smoothing: 0.0,
        });
        let e = strider_runtime::blob::encoded_len(&m);
        assert!(
            matches!(e, Err(EncodeError::Invalid(BlobError::Capacity { .. }))),
            "window {window}: {e:?}"
        );
    }
    // Smoothing outside [0, 1).
    for smoothing in [-0.1f32, 1.0, f32::NAN] {
        let p = Policy::from_bytes(&r.blob).expect("valid");
        let mut m = p.manifest.clone();
        m.estimator = Some(strider_runtime::blob::EstimatorSpec {
            window: 2,
            hidden: heapless::Vec::new(),
            smoothing,
        });
        assert!(
            matches!(
                strider_runtime::blob::encoded_len(&m),
                Err(EncodeError::Invalid(BlobError::Architecture { .. }))
            ),
            "smoothing {smoothing}"
        );
    }
    // A model without a ground embedding has nothing to estimate.
    let mlp = common::random_policy(ModelKind::Mlp, 3, 0, 0, &[16], 4, false, 2);
    let p = Policy::from_bytes(&mlp.blob).expect("valid");
    let mut m = p.manifest.clone();
    m.estimator = Some(strider_runtime::blob::EstimatorSpec {
        window: 2,
        hidden: heapless::Vec::new(),
        smoothing: 0.0,
    });
    assert!(matches!(
        strider_runtime::blob::encoded_len(&m),
        Err(EncodeError::Invalid(BlobError::Architecture { .. }))
    ));
    // No estimator, wrong lengths, non-finite observations.
    let mut w = GroundWindow::new();
    let obs = [0.1f32; 11];
    assert_eq!(w.push(&p, &obs, &[0.0; 3]), Err(ForwardError::NoEstimator));
    let e = r.with_estimator(2, &[4], 3);
    let p = Policy::from_bytes(&e.blob).expect("valid");
    assert!(matches!(
        w.push(&p, &obs[..10], &[0.0; 3]),
        Err(ForwardError::ObsLength { .. })
    ));
    assert!(matches!(
        w.push(&p, &obs, &[0.0; 2]),
        Err(ForwardError::ActionBuffer { .. })
    ));
    let mut nan = obs;
    nan[4] = f32::NAN;
    assert_eq!(
        w.push(&p, &nan, &[0.0; 3]),
        Err(ForwardError::NonFiniteObservation { index: 4 })
    );
    assert_eq!(w.estimate(&p, 99), Err(ForwardError::UnknownRobot(99)));
    // Any flipped byte of the estimator's tensors is caught by the CRC.
    let q = Policy::from_bytes(&e.blob).expect("valid");
    let t = q
        .manifest
        .tensors
        .iter()
        .find(|t| t.role == Role::EstimatorWeight(0))
        .expect("weight");
    let mut bad = e.blob.clone();
    bad[t.offset as usize + 5] ^= 0x10;
    assert!(matches!(
        Policy::from_bytes(&bad),
        Err(BlobError::CrcMismatch { .. })
    ));
}

/// With smoothing λ the estimate follows `m ← λ m + (1 − λ) logits` from zeros (a clear
/// starts it again).
#[test]
fn smoothing_chooses_by_the_running_average_of_the_logits() {
    let r = policy(41);
    let base = r.with_estimator(2, &[8], 6);
    let p0 = Policy::from_bytes(&base.blob).expect("valid");
    let mut m = p0.manifest.clone();
    let spec = m.estimator.as_mut().expect("estimator");
    spec.smoothing = 0.75;
    // The same tensors with smoothing 0.75.
    let mut values = Vec::new();
    for (role, rows, cols) in strider_runtime::blob::manifest_tensors(&m) {
        let mut v = vec![0.0f32; rows as usize * cols as usize];
        p0.logical_values(role, &mut v).expect("tensor");
        values.push(v);
    }
    let refs: Vec<&[f32]> = values.iter().map(|v| v.as_slice()).collect();
    let mut blob = vec![0u8; strider_runtime::blob::encoded_len(&m).expect("len")];
    strider_runtime::blob::encode(&m, &refs, &mut blob).expect("encode");
    let p = Policy::from_bytes(&blob).expect("valid");
    let mut w = GroundWindow::new();
    let mut average = [0.0f32; 3];
    for k in 0..8 {
        let obs: Vec<f32> = (0..11)
            .map(|i| ((k * 5 + i * 2) % 9) as f32 * 0.5 - 2.0)
            .collect();
        w.push(&p, &obs, &[0.0; 3]).expect("push");
        let g = w.estimate(&p, 0).expect("estimate");
        for (m, &l) in average.iter_mut().zip(w.logits(&p)) {
            *m = 0.75 * *m + 0.25 * l;
        }
        assert_eq!(w.average(&p), &average[..], "step {k}");
        let best = (0..3).fold(0, |b, i| if average[i] > average[b] { i } else { b });
        assert_eq!(g as usize, best, "step {k}");
    }
    w.clear();
    assert!(w.average(&p).iter().all(|&m| m == 0.0));
}
