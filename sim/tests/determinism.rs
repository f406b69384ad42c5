//! The same seed gives bit-identical trajectories whatever the thread count, and resets are
//! bit-identical to fresh worlds.

use rand::{Rng, SeedableRng};
use strider_sim::batch::{env_seed, Batch};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::family::Pool;

fn run(threads: usize, steps: usize) -> Vec<Vec<u64>> {
    let pool = Pool::load_default().expect("default pool");
    let worlds: Vec<_> = pool
        .split("train")
        .expect("train split")
        .into_iter()
        .take(6)
        .map(|t| (t.robot, t.ground))
        .collect();
    let tp = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    tp.install(|| {
        let mut batch = Batch::new(&worlds, 42);
        let mut trace = Vec::new();
        // Lock-step half of the way, chunked the other half: both paths must agree.
        for t in 0..steps / 2 {
            let actions: Vec<Vec<f64>> = (0..batch.len())
                .map(|i| {
                    let mut r = rand::rngs::SmallRng::seed_from_u64(env_seed(t as u64, i));
                    (0..3).map(|_| r.random_range(-1.0..1.0)).collect()
                })
                .collect();
            let out = batch.step(&actions).expect("step");
            trace.push(
                out.iter()
                    .flat_map(|s| s.obs.iter().map(|v| v.to_bits()))
                    .collect(),
            );
        }
        let chunks = batch.par_chunks(|chunk| {
            let mut local = Vec::new();
            for t in steps / 2..steps {
                for slot in chunk.iter_mut() {
                    let mut r = rand::rngs::SmallRng::seed_from_u64(env_seed(t as u64, slot.index));
                    let a: Vec<f64> = (0..3).map(|_| r.random_range(-1.0..1.0)).collect();
                    let s = slot.step(&a).expect("step");
                    local.push((
                        slot.index,
                        t,
                        s.obs.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    ));
                }
            }
            local
        });
        let mut flat: Vec<_> = chunks.into_iter().flatten().collect();
        flat.sort_by_key(|(i, t, _)| (*t, *i));
        trace.extend(flat.into_iter().map(|(_, _, o)| o));
        trace
    })
}

#[test]
fn same_seed_same_bits_on_one_and_two_threads() {
    let a = run(1, 160);
    let b = run(2, 160);
    assert_eq!(a.len(), b.len());
    for (t, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "step {t} differs");
    }
}

#[test]
fn reset_is_bit_identical_to_a_fresh_world() {
    let pool = Pool::load_default().expect("default pool");
    let task = pool.task("hopper-05:snow").expect("task");
    let actions = |t: usize| {
        [
            0.4 * (t as f64 * 0.3).sin(),
            -0.5,
            0.7 * (t as f64 * 0.2).cos(),
        ]
    };
    // A world that already ran an episode, then is re-seeded and reset ...
    let mut used = Env::new(&task.robot, &task.ground, EnvConfig::default(), 1);
    used.reset();
    for t in 0..60 {
        used.step(&actions(t)).expect("step");
    }
    used.seed(9);
    let o1 = used.reset();
    // ... and a fresh one with that seed.
    let mut fresh = Env::new(&task.robot, &task.ground, EnvConfig::default(), 9);
    let o2 = fresh.reset();
    assert_eq!(o1, o2);
    for t in 0..80 {
        let a = used.step(&actions(t)).expect("step");
        let b = fresh.step(&actions(t)).expect("step");
        assert_eq!(a, b, "step {t}");
        assert_eq!(used.observation(), fresh.observation(), "step {t}");
    }
}
