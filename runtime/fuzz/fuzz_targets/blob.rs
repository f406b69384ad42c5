//! Arbitrary bytes into the blob decoder; whatever decodes must also run.
#![no_main]
use libfuzzer_sys::fuzz_target;
use strider_runtime::blob::Policy;
use strider_runtime::model::{forward, Workspace};

fuzz_target!(|data: &[u8]| {
    if let Ok(p) = Policy::from_bytes(data) {
        let mut ws = Workspace::new();
        let obs = [0.25f32; 64];
        let mut a = [0.0f32; 16];
        let n = (p.manifest.arch.obs_dim as usize).min(obs.len());
        let _ = forward(&p, &mut ws, &obs[..n], 0, 0, &mut a);
    }
});
