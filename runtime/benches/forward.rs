//! Criterion benchmark of the forward pass and the full controller step on the golden
//! blobs (paper-size and compact GNN-embedding, and the PPO MLP). The same figures with
//! percentiles: `strider bench runtime`.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use strider_runtime::blob::Policy;
use strider_runtime::controller::{Controller, ControllerConfig};
use strider_runtime::model::{forward, macs, Workspace};
use strider_runtime::protocol::Message;

fn blob(name: &str) -> Vec<u8> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    std::fs::read(p).expect("golden blob")
}

fn bench(c: &mut Criterion) {
    for name in [
        "golden-gnn-paper.blob",
        "golden-gnn-compact.blob",
        "golden-mlp.blob",
    ] {
        let bytes = blob(name);
        let p = Policy::from_bytes(&bytes).expect("valid");
        let label = format!("{} ({} MACs)", name.trim_end_matches(".blob"), macs(&p));
        let mut ws = Box::new(Workspace::new());
        let obs = [
            1.2f32, 0.01, -0.2, -0.4, 0.1, 0.8, -0.1, 0.2, 1.5, -2.0, 0.4,
        ];
        let mut a = [0.0f32; 3];
        c.bench_function(&format!("forward {label}"), |b| {
            b.iter(|| forward(&p, &mut ws, black_box(&obs), 1, 2, &mut a).expect("forward"))
        });
        let mut cfg = ControllerConfig::for_period(8000);
        cfg.heartbeat_us = 0;
        let mut ctl = Box::new(Controller::new(p.clone(), cfg, 0));
        ctl.on_message(
            Message::TaskSelect {
                robot: 1,
                ground: 2,
            },
            0,
        );
        let mut now = 0u64;
        c.bench_function(&format!("control step {label}"), |b| {
            b.iter(|| {
                now += 8000;
                for j in 0..3u8 {
                    ctl.on_message(
                        Message::JointSensor {
                            joint: j,
                            angle: -0.1,
                            velocity: 0.2,
                        },
                        now,
                    );
                }
                ctl.on_message(Message::BasePose { z: 1.2, pitch: 0.0 }, now);
                ctl.on_message(Message::BaseVelocity { vx: 0.5, vz: 0.0 }, now);
                ctl.on_message(Message::BaseRate { pitch_rate: 0.0 }, now);
                while let Some(m) = ctl.poll(now) {
                    black_box(m);
                }
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
