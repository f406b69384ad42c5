#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use strider_sim::*;
use rand::{Rng, SeedableRng};
fn run(id: u64, n: usize) -> f64 {
    let imp = mjcf::import_file(std::path::Path::new("sim/data/mjcf/hopper.xml")).unwrap();
    let mut env = env::Env::new(&imp.robot, &ground::GroundDesc::mujoco_default(), env::EnvConfig::default(), id);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(id);
    env.reset();
    let t = std::time::Instant::now();
    for _ in 0..n {
        let a: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let info = env.step(&a).unwrap();
        if info.terminated || info.truncated { env.reset(); }
    }
    n as f64 / t.elapsed().as_secs_f64()
}
fn main() {
    let n = 30000;
    println!("1 thread: {:.0}", run(0, n));
    let t = std::time::Instant::now();
    let hs: Vec<_> = (0..2).map(|i| std::thread::spawn(move || run(i, n))).collect();
    let r: Vec<f64> = hs.into_iter().map(|h| h.join().unwrap()).collect();
    println!("2 threads each: {:?}, total {:.0}", r, 2.0 * n as f64 / t.elapsed().as_secs_f64());
}
