//! Blob round trips, every malformed case, and the forward pass against an independent f64
//! reference on random policies of several shapes.

mod common;

use common::{random_policy, GROUND_NAMES, ROBOT_NAMES};
use rand::{Rng, SeedableRng};
use strider_runtime::blob::{crc32, BlobError, ModelKind, Policy, Role, HEADER_LEN};
use strider_runtime::model::{forward, macs, Workspace};

/// (kind, joints, hidden, rounds, head layers, embedding width, tree graph)
type Shape = (ModelKind, usize, u16, u8, Vec<u16>, u16, bool);

fn shapes() -> Vec<Shape> {
    vec![
        (ModelKind::GnnEmbedding, 3, 64, 3, vec![64], 16, false),
        (ModelKind::GnnEmbedding, 3, 32, 2, vec![32], 8, false),
        (ModelKind::GnnEmbedding, 6, 16, 1, vec![16, 8], 4, true),
        (ModelKind::GnnEmbedding, 1, 8, 4, vec![], 2, false),
        (ModelKind::Mlp, 3, 0, 0, vec![64, 64], 0, false),
        (
            ModelKind::MlpRobotEmbedding,
            3,
            0,
            0,
            vec![64, 64],
            16,
            false,
        ),
        (ModelKind::MlpEmbedding, 5, 0, 0, vec![32], 8, false),
    ]
}

#[test]
fn forward_matches_the_f64_reference_on_random_blobs() {
    let mut ws = Workspace::new();
    for (i, (kind, joints, hidden, rounds, layers, embed, tree)) in shapes().into_iter().enumerate()
    {
        for seed in 0..4u64 {
            let r = random_policy(
                kind,
                joints,
                hidden,
                rounds,
                &layers,
                embed,
                tree,
                100 * i as u64 + seed,
            );
            let p = Policy::from_bytes(&r.blob).expect("valid");
            let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
            for _ in 0..8 {
                let obs: Vec<f32> = (0..r.arch.obs_dim)
                    .map(|_| rng.random_range(-3.0..3.0))
                    .collect();
                let (robot, ground) = (
                    rng.random_range(0..ROBOT_NAMES.len()),
                    rng.random_range(0..GROUND_NAMES.len()),
                );
                let mut act = [0.0f32; 16];
                let n = forward(&p, &mut ws, &obs, robot as u16, ground as u16, &mut act)
                    .expect("forward");
                assert_eq!(n, joints);
                let want = r.reference(&obs, robot, ground);
                for k in 0..n {
                    let d = (act[k] as f64 - want[k]).abs();
                    assert!(
                        d < 1e-5,
                        "{kind:?} seed {seed} action {k}: {} vs {} (Δ {d})",
                        act[k],
                        want[k]
                    );
                }
            }
            assert!(macs(&p) > 0);
        }
    }
}

#[test]
fn forward_is_deterministic_and_embeddings_matter() {
    let r = random_policy(ModelKind::GnnEmbedding, 3, 32, 2, &[32], 8, false, 7);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let obs = [
        1.2f32, 0.01, -0.2, -0.3, 0.1, 0.5, -0.1, 0.2, 1.0, -2.0, 0.3,
    ];
    let mut ws = Workspace::new();
    let run = |ws: &mut Workspace, robot, ground| {
        let mut a = [0.0f32; 3];
        forward(&p, ws, &obs, robot, ground, &mut a).expect("forward");
        a.map(f32::to_bits)
    };
    let a = run(&mut ws, 1, 2);
    assert_eq!(
        a,
        run(&mut Workspace::new(), 1, 2),
        "same bits from a fresh workspace"
    );
    assert_ne!(a, run(&mut ws, 0, 2), "robot embedding changes the action");
    assert_ne!(a, run(&mut ws, 1, 0), "ground embedding changes the action");
}

#[test]
fn forward_rejects_bad_calls() {
    use strider_runtime::model::ForwardError;
    let r = random_policy(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 1);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut ws = Workspace::new();
    let mut a = [0.0f32; 3];
    let obs = [0.0f32; 11];
    assert_eq!(
        forward(&p, &mut ws, &obs[..10], 0, 0, &mut a),
        Err(ForwardError::ObsLength { got: 10, want: 11 })
    );
    assert_eq!(
        forward(&p, &mut ws, &obs, 9, 0, &mut a),
        Err(ForwardError::UnknownRobot(9))
    );
    assert_eq!(
        forward(&p, &mut ws, &obs, 0, 3, &mut a),
        Err(ForwardError::UnknownGround(3))
    );
    assert_eq!(
        forward(&p, &mut ws, &obs, 0, 0, &mut a[..2]),
        Err(ForwardError::ActionBuffer { got: 2, want: 3 })
    );
    let mut bad = obs;
    bad[4] = f32::NAN;
    assert_eq!(
        forward(&p, &mut ws, &bad, 0, 0, &mut a),
        Err(ForwardError::NonFiniteObservation { index: 4 })
    );
}

#[test]
fn round_trip_keeps_manifest_and_tensors() {
    let r = random_policy(ModelKind::GnnEmbedding, 3, 64, 3, &[64], 16, false, 3);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    assert_eq!(p.manifest.arch, r.arch);
    assert_eq!(p.robot_id("r3"), Some(3));
    assert_eq!(p.ground_id("snow"), Some(1));
    assert_eq!(p.size(), r.blob.len());
    assert_eq!(p.manifest.control_period_us, 8000);
    for (role, rows, _cols, values) in &r.tensors {
        let t = p.tensor(*role).expect("tensor");
        if matches!(role, Role::RoundWeight(_) | Role::LayerWeight(_)) {
            assert_eq!(
                t.len(),
                (*rows as usize).div_ceil(4) * 4 * values.len() / *rows as usize
            );
        } else {
            let got: Vec<f32> = (0..t.len()).map(|i| t.get(i)).collect();
            assert_eq!(&got, values);
        }
    }
    // Tensors are 16-byte aligned in the blob.
    for t in &p.manifest.tensors {
        assert_eq!(t.offset % 16, 0);
    }
}

fn fix_crc(b: &mut [u8]) {
    let n = b.len();
    let c = crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&c.to_le_bytes());
}

#[test]
fn every_malformed_case_has_its_own_error() {
    let r = random_policy(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 5);
    let good = r.blob.clone();
    assert!(matches!(
        Policy::from_bytes(&good[..10]),
        Err(BlobError::Truncated { .. })
    ));
    assert!(matches!(
        Policy::from_bytes(&good[..good.len() - 1]),
        Err(BlobError::LengthMismatch { .. })
    ));
    let mut b = good.clone();
    b[0] = b'X';
    assert_eq!(Policy::from_bytes(&b).err(), Some(BlobError::BadMagic));
    let mut b = good.clone();
    b[4] = 9;
    assert_eq!(
        Policy::from_bytes(&b).err(),
        Some(BlobError::UnsupportedVersion { found: 9 })
    );
    let mut b = good.clone();
    let last = b.len() - 10;
    b[last] ^= 0x40;
    assert!(matches!(
        Policy::from_bytes(&b),
        Err(BlobError::CrcMismatch { .. })
    ));
    // NaN weight, with a valid CRC: rejected by the finiteness check.
    let mut b = good.clone();
    let p = Policy::from_bytes(&good).expect("valid");
    let at = p
        .manifest
        .tensors
        .iter()
        .find(|t| t.role == Role::LayerWeight(0))
        .expect("w")
        .offset as usize;
    b[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    fix_crc(&mut b);
    assert!(matches!(
        Policy::from_bytes(&b),
        Err(BlobError::NonFinite {
            role: Role::LayerWeight(0),
            index: 0
        })
    ));
    // Garbage manifest with a valid CRC.
    let mut b = good.clone();
    for x in &mut b[HEADER_LEN..HEADER_LEN + 6] {
        *x = 0xff;
    }
    fix_crc(&mut b);
    assert!(matches!(
        Policy::from_bytes(&b),
        Err(BlobError::Manifest)
            | Err(BlobError::Architecture { .. })
            | Err(BlobError::Capacity { .. })
    ));
    // Capacity: a hidden width beyond the runtime's.
    let big = std::panic::catch_unwind(|| {
        random_policy(ModelKind::GnnEmbedding, 3, 200, 1, &[8], 4, false, 1)
    });
    assert!(
        big.is_err(),
        "the encoder refuses capacities the decoder would refuse"
    );
}

#[test]
fn shape_mismatch_is_its_own_error() {
    use strider_runtime::blob::{encode, encoded_len, required_tensors, Manifest};
    let r = random_policy(ModelKind::Mlp, 3, 0, 0, &[16], 0, false, 2);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    // Re-encode with a manifest whose layer is wider than its tensors: the encoder refuses.
    let mut m: Manifest = p.manifest.clone();
    m.arch.layers[0] = 17;
    let values: Vec<&[f32]> = r.tensors.iter().map(|t| t.3.as_slice()).collect();
    let mut out = vec![0u8; encoded_len(&m).expect("len")];
    assert!(encode(&m, &values, &mut out).is_err());
    assert_eq!(required_tensors(&m.arch, 5, 3).len(), values.len());
}

#[test]
fn action_limits_out_of_order_are_refused() {
    use strider_runtime::blob::{encode, encoded_len};
    let r = random_policy(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 6);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    // Decoding: a low limit above its high, with a valid CRC (the forward pass clamps into
    // [low, high], which has no meaning then).
    let low = p
        .manifest
        .tensors
        .iter()
        .find(|t| t.role == Role::ActionLow)
        .expect("low")
        .offset as usize;
    let mut b = r.blob.clone();
    b[low + 4..low + 8].copy_from_slice(&2.5f32.to_le_bytes());
    fix_crc(&mut b);
    assert_eq!(
        Policy::from_bytes(&b).err(),
        Some(BlobError::ActionLimits {
            role: Role::ActionLow,
            index: 1
        })
    );
    // Encoding: the same limits are refused before a byte is written.
    let mut values: Vec<Vec<f32>> = r.tensors.iter().map(|t| t.3.clone()).collect();
    let at = r
        .tensors
        .iter()
        .position(|t| t.0 == Role::ActionLow)
        .expect("low");
    values[at][1] = 2.5;
    let values: Vec<&[f32]> = values.iter().map(Vec::as_slice).collect();
    let mut out = vec![0u8; encoded_len(&p.manifest).expect("len")];
    assert!(matches!(
        encode(&p.manifest, &values, &mut out),
        Err(strider_runtime::blob::EncodeError::Invalid(
            BlobError::ActionLimits { index: 1, .. }
        ))
    ));
}

#[test]
fn flipping_any_single_byte_is_rejected() {
    let r = random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 11);
    for i in 0..r.blob.len() {
        for bit in [0x01u8, 0x80] {
            let mut b = r.blob.clone();
            b[i] ^= bit;
            assert!(
                Policy::from_bytes(&b).is_err(),
                "flip of byte {i} (mask {bit:#x}) accepted"
            );
        }
    }
}

#[test]
fn decoder_reports_capacity_exceeded() {
    use strider_runtime::blob::{Manifest, MAX_HIDDEN};
    let r = random_policy(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 8);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    // Rewrite the manifest with a hidden width beyond the runtime's, keep the rest, and
    // re-seal the header and CRC by hand (the encoder would refuse to write it).
    let mut m: Manifest = p.manifest.clone();
    m.arch.hidden = (MAX_HIDDEN + 1) as u16;
    let mbytes = postcard::to_allocvec_fallback(&m);
    let data_offset = u32::from_le_bytes(r.blob[12..16].try_into().expect("4")) as usize;
    assert!(
        HEADER_LEN + mbytes.len() <= data_offset,
        "fits the old slot"
    );
    let mut b = r.blob.clone();
    b[HEADER_LEN..HEADER_LEN + mbytes.len()].copy_from_slice(&mbytes);
    b[8..12].copy_from_slice(&(mbytes.len() as u32).to_le_bytes());
    fix_crc(&mut b);
    assert_eq!(
        Policy::from_bytes(&b).err(),
        Some(BlobError::Capacity {
            what: "hidden units",
            value: MAX_HIDDEN + 1,
            max: MAX_HIDDEN
        })
    );
}

mod postcard {
    pub fn to_allocvec_fallback<T: serde::Serialize>(t: &T) -> Vec<u8> {
        let mut buf = vec![0u8; 8192];
        let n = ::postcard::to_slice(t, &mut buf).expect("serialise").len();
        buf.truncate(n);
        buf
    }
}

/// The runtime's actions on eight random observations (robot 1, ground 2) are the f64
/// reference's within 1e-5.
fn matches_the_reference(
    r: &common::Random,
    p: &Policy<'_>,
    ws: &mut Workspace,
    seed: u64,
    what: &str,
) {
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    for _ in 0..8 {
        let obs: Vec<f32> = (0..r.arch.obs_dim)
            .map(|_| rng.random_range(-3.0..3.0))
            .collect();
        let mut act = [0.0f32; 16];
        let n = forward(p, ws, &obs, 1, 2, &mut act).expect("forward");
        let want = r.reference(&obs, 1, 2);
        for k in 0..n {
            let d = (act[k] as f64 - want[k]).abs();
            assert!(d < 1e-5, "{what}, action {k}: Δ {d}");
        }
    }
}

/// The paper's FeatureUpdate MLP (two and three layers per round): a version-2 blob whose
/// forward pass matches the f64 reference; a single-layer update stays version 1.
#[test]
fn multi_layer_feature_update_is_version_2_and_matches_the_reference() {
    use common::random_policy_with_update;
    let mut ws = Workspace::new();
    for update_layers in [1u8, 2, 3] {
        let r = random_policy_with_update(
            ModelKind::GnnEmbedding,
            3,
            16,
            2,
            &[16],
            4,
            false,
            40 + update_layers as u64,
            update_layers,
        );
        let p = Policy::from_bytes(&r.blob).expect("valid");
        let version = u16::from_le_bytes([r.blob[4], r.blob[5]]);
        assert_eq!(version, if update_layers > 1 { 2 } else { 1 });
        assert_eq!(p.format_version(), version);
        assert_eq!(p.manifest.arch.update_layers, update_layers);
        matches_the_reference(&r, &p, &mut ws, 9, &format!("{update_layers} layers"));
        // Each extra layer is H × H per node per round.
        let one = random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 1);
        let base = macs(&Policy::from_bytes(&one.blob).expect("valid"));
        assert_eq!(
            macs(&p),
            base + 2 * 4 * 16 * 16 * (update_layers as usize - 1)
        );
    }
}

/// Node embeddings: a version-4 blob whose forward pass matches the f64 reference, whose
/// node rows change the actions, and whose MACs grow by the first round's wider input.
#[test]
fn node_embeddings_are_version_4_and_match_the_reference() {
    let mut ws = Workspace::new();
    let r = common::random_gnn_policy(
        ModelKind::GnnEmbedding,
        3,
        (16, 2),
        &[16],
        4,
        false,
        61,
        (1, 6),
    );
    assert_eq!(u16::from_le_bytes([r.blob[4], r.blob[5]]), 4);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    assert_eq!(p.format_version(), 4);
    assert_eq!(p.manifest.arch.node_embed, 6);
    let table = p.tensor(Role::NodeEmbedding(0)).expect("node table");
    assert_eq!(table.len(), 4 * 6, "one row per node");
    matches_the_reference(&r, &p, &mut ws, 5, "node embeddings");
    let mut zeroed = r.blob.clone();
    // The same weights with every node row zeroed act differently.
    let at = p
        .manifest
        .tensors
        .iter()
        .find(|t| t.role == Role::NodeEmbedding(0))
        .expect("table")
        .offset as usize;
    zeroed[at..at + 4 * 24].fill(0);
    let crc = strider_runtime::blob::crc32(&zeroed[..zeroed.len() - 4]);
    let end = zeroed.len();
    zeroed[end - 4..].copy_from_slice(&crc.to_le_bytes());
    let q = Policy::from_bytes(&zeroed).expect("valid");
    let obs = vec![0.3f32; r.arch.obs_dim as usize];
    let (mut a, mut b) = ([0.0f32; 16], [0.0f32; 16]);
    forward(&p, &mut ws, &obs, 0, 0, &mut a).expect("forward");
    forward(&q, &mut ws, &obs, 0, 0, &mut b).expect("forward");
    assert_ne!(a[..3], b[..3]);
    // The first round reads 5 + 6 values per node and per neighbour mean.
    let plain = random_policy(ModelKind::GnnEmbedding, 3, 16, 2, &[16], 4, false, 61);
    let base = macs(&Policy::from_bytes(&plain.blob).expect("valid"));
    assert_eq!(macs(&p), base + 4 * 16 * 2 * 6);
}

/// Only a GNN has node embeddings, and no wider than an embedding may be.
#[test]
fn node_embeddings_outside_a_gnn_or_the_capacity_are_refused() {
    use strider_runtime::blob::{encoded_len, EncodeError, Manifest};
    let r = common::random_gnn_policy(
        ModelKind::GnnEmbedding,
        3,
        (8, 1),
        &[8],
        4,
        false,
        3,
        (1, 2),
    );
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let mut m: Manifest<'_> = p.manifest.clone();
    m.arch.node_embed = 33;
    assert!(matches!(
        encoded_len(&m),
        Err(EncodeError::Invalid(BlobError::Capacity { .. }))
    ));
    let mlp = random_policy(ModelKind::Mlp, 3, 0, 0, &[8], 4, false, 3);
    let mut m: Manifest<'_> = Policy::from_bytes(&mlp.blob).expect("valid").manifest;
    m.arch.node_embed = 2;
    assert!(matches!(
        encoded_len(&m),
        Err(EncodeError::Invalid(BlobError::Architecture { .. }))
    ));
}

/// A version-2 blob's extension is checked like the rest: an update depth of 0 or past the
/// capacity is refused with its own error, not run.
#[test]
fn a_bad_feature_update_depth_is_refused() {
    use strider_runtime::blob::Manifest;
    let r =
        common::random_policy_with_update(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 3, 2);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let m: Manifest<'_> = p.manifest.clone();
    let mut arch = m.arch.clone();
    for bad in [0u8, 4] {
        arch.update_layers = bad;
        let e = strider_runtime::blob::check_architecture(&arch, &m.graph).unwrap_err();
        assert!(
            matches!(
                e,
                BlobError::Architecture { .. } | BlobError::Capacity { .. }
            ),
            "{e:?}"
        );
    }
    // An MLP has no feature update.
    let mlp = random_policy(ModelKind::Mlp, 3, 0, 0, &[8], 0, false, 4);
    let mp = Policy::from_bytes(&mlp.blob).expect("valid");
    let mut a = mp.manifest.arch.clone();
    a.update_layers = 2;
    assert!(strider_runtime::blob::check_architecture(&a, &mp.manifest.graph).is_err());
}

/// A blend of ground rows is the row it names at weight 1 and 0 (NaN reads as 0), and a
/// blend from a ground the blob lacks is refused as an unknown ground.
#[test]
fn a_blended_ground_row_ends_on_its_rows() {
    use strider_runtime::model::{forward_blended, ForwardError, GroundRow};
    let r = random_policy(ModelKind::GnnEmbedding, 3, 8, 1, &[8], 4, false, 7);
    let p = Policy::from_bytes(&r.blob).expect("valid");
    let obs = vec![0.3f32; p.manifest.arch.obs_dim as usize];
    let run = |row: GroundRow| {
        let mut a = [0.0f32; 3];
        forward_blended(&p, &mut Workspace::new(), &obs, 1, row, &mut a).map(|_| a)
    };
    let blend = |from, weight| GroundRow::Blend {
        from,
        to: 2,
        weight,
    };
    assert_eq!(run(blend(0, 1.0)), run(GroundRow::One(0)));
    assert_eq!(run(blend(0, 7.0)), run(GroundRow::One(0)), "clamped");
    assert_eq!(run(blend(0, 0.0)), run(GroundRow::One(2)));
    assert_eq!(run(blend(0, f32::NAN)), run(GroundRow::One(2)));
    assert_ne!(run(blend(0, 0.5)), run(GroundRow::One(0)));
    let grounds = p.manifest.grounds.len() as u16;
    assert_eq!(
        run(blend(grounds, 0.5)),
        Err(ForwardError::UnknownGround(grounds))
    );
}
