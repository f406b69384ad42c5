//! Loading a blob and running 10,000 control steps allocates nothing: a counting global
//! allocator watches the whole run (no test harness, so nothing else runs in between).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use strider_runtime::blob::{ModelKind, Policy};
use strider_runtime::controller::{Controller, ControllerConfig};
use strider_runtime::protocol::{
    decode_can, encode_can, encode_serial, Message, SerialDecoder, MAX_SERIAL_FRAME,
};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn run(blob: &[u8]) -> (usize, u32) {
    COUNTING.store(true, Ordering::SeqCst);
    let policy = Policy::from_bytes(blob).expect("valid");
    let mut cfg = ControllerConfig::for_period(8000);
    cfg.heartbeat_us = 50_000;
    let mut c = Controller::new(policy, cfg, 0);
    c.on_message(
        Message::TaskSelect {
            robot: 1,
            ground: 2,
        },
        0,
    );
    let mut serial = SerialDecoder::new();
    let mut buf = [0u8; MAX_SERIAL_FRAME];
    let mut commands = 0u32;
    for step in 0..10_000u64 {
        let now = step * 8000;
        let x = step as f32 * 0.01;
        // Sensors arrive as CAN frames and as serial bytes, both decoded here.
        for j in 0..3u8 {
            let f = encode_can(&Message::JointSensor {
                joint: j,
                angle: -0.2 * x.sin(),
                velocity: x.cos(),
            })
            .expect("frame");
            c.on_message(decode_can(&f).expect("decodes"), now);
        }
        for m in [
            Message::BasePose {
                z: 1.2,
                pitch: 0.01 * x.sin(),
            },
            Message::BaseVelocity { vx: 0.5, vz: 0.0 },
            Message::BaseRate { pitch_rate: 0.1 },
        ] {
            let n = encode_serial(&m, &mut buf).expect("frame");
            for &b in &buf[..n] {
                if let Some(Ok(msg)) = serial.feed(b) {
                    c.on_message(msg, now);
                }
            }
        }
        while let Some(m) = c.poll(now) {
            if matches!(m, Message::Command { .. }) {
                commands += 1;
            }
        }
    }
    COUNTING.store(false, Ordering::SeqCst);
    (ALLOCS.load(Ordering::SeqCst), commands)
}

fn main() {
    // The counter itself works: one Vec, one allocation.
    COUNTING.store(true, Ordering::SeqCst);
    let v = std::hint::black_box(vec![1u8; 3]);
    COUNTING.store(false, Ordering::SeqCst);
    drop(v);
    assert_eq!(
        ALLOCS.swap(0, Ordering::SeqCst),
        1,
        "the counting allocator sees allocations"
    );

    // Built before counting starts (the test helper uses Vec); the runtime never allocates.
    let blob = common::random_policy(ModelKind::GnnEmbedding, 3, 64, 3, &[64], 16, false, 5).blob;
    let handle = std::thread::Builder::new()
        .stack_size(8 << 20)
        .spawn(move || run(&blob))
        .expect("thread");
    let (allocs, commands) = handle.join().expect("run");
    println!("load + 10000 control steps: {allocs} allocations, {commands} commands");
    let copies = strider_runtime::controller::DEFAULT_COMMAND_REPEAT as u32;
    assert_eq!(
        commands,
        30_000 * copies,
        "three commands per step, each in its copies"
    );
    assert_eq!(allocs, 0, "the runtime allocated");
    println!("1 passed, 0 failed");
}
