//! Arbitrary bytes into every decoder never panic. CI runs 100,000 cases per decoder
//! (`PROPTEST_CASES` overrides); `runtime/fuzz/` has cargo-fuzz targets for longer runs.

mod common;

use proptest::prelude::*;
use strider_runtime::blob::{ModelKind, Policy};
use strider_runtime::model::{forward, Workspace};
use strider_runtime::protocol::{decode_can, decode_serial, CanFrame, SerialDecoder};

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000)
}

fn load_and_run(b: &[u8]) {
    if let Ok(p) = Policy::from_bytes(b) {
        let mut ws = Workspace::new();
        let mut a = [0.0f32; 16];
        let obs = vec![0.5f32; p.manifest.arch.obs_dim as usize];
        let _ = forward(&p, &mut ws, &obs, 0, 0, &mut a);
    }
}

/// A valid blob: version 1, or version 2 (a two-layer feature update).
fn valid_blob(v2: bool) -> Vec<u8> {
    let update_layers = if v2 { 2 } else { 1 };
    common::random_policy_with_update(
        ModelKind::GnnEmbedding,
        3,
        8,
        2,
        &[8],
        4,
        false,
        99,
        update_layers,
    )
    .blob
}

/// `b` with its CRC recomputed, so that edits reach the decoders behind the checksum.
fn with_fixed_crc(mut b: Vec<u8>) -> Vec<u8> {
    let n = b.len();
    let crc = strider_runtime::blob::crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
    b
}

/// Every single-byte edit of the manifest section, to every value, with the CRC fixed up:
/// rejected with an error or runnable, never a panic. Exhaustive, so every single-byte class
/// (e.g. one that leaves an action's lower limit above its upper one) is covered on every
/// run, not by chance.
#[test]
fn every_single_byte_manifest_edit_is_rejected_or_runs() {
    for v2 in [false, true] {
        let valid = valid_blob(v2);
        let mlen = u32::from_le_bytes([valid[8], valid[9], valid[10], valid[11]]) as usize;
        for i in 24..24 + mlen {
            for v in 0..=255u8 {
                let mut b = valid.clone();
                b[i] = v;
                load_and_run(&with_fixed_crc(b));
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn blob_decoder_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = Policy::from_bytes(&bytes);
    }

    #[test]
    fn can_decoder_never_panics(id in 0u16..0x800, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
        let f = CanFrame::new(id, &data).expect("valid frame");
        let _ = decode_can(&f);
    }

    #[test]
    fn serial_and_cobs_decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
        let _ = decode_serial(&bytes);
        let mut d = SerialDecoder::new();
        for b in &bytes {
            let _ = d.feed(*b);
        }
        let _ = d.feed(0);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases() / 10, failure_persistence: None, ..ProptestConfig::default() })]

    /// Mutations inside the manifest section (its extension included) with the CRC fixed
    /// up, so that they reach the manifest decoder and the checks after it: rejected with an
    /// error or valid, never a panic.
    #[test]
    fn manifest_mutations_with_a_valid_crc_never_panic(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..4), v2 in any::<bool>()) {
        let mut b = valid_blob(v2);
        let mlen = u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize;
        for (i, v) in edits {
            b[24 + i % mlen] = v;
        }
        load_and_run(&with_fixed_crc(b));
    }

    /// Mutated valid blobs: rejected, or (if the mutation kept the CRC valid, which a random
    /// mutation practically never does) runnable without panicking.
    #[test]
    fn mutated_blobs_are_rejected_or_run(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..4), cut in any::<usize>()) {
        let mut b = valid_blob(cut % 2 == 1);
        for (i, v) in edits {
            let n = b.len();
            b[i % n] = v;
        }
        if cut % 5 == 0 {
            b.truncate(cut % (b.len() + 1));
        }
        load_and_run(&b);
    }
}
