use strider_sim::*;
use rand::{Rng, SeedableRng};
fn main() {
    let imp = mjcf::import_file(std::path::Path::new("sim/data/mjcf/hopper.xml")).unwrap();
    let mut env = env::Env::new(&imp.robot, &ground::GroundDesc::mujoco_default(), env::EnvConfig::default(), 0);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
    env.reset();
    let t = std::time::Instant::now();
    let n: usize = std::env::var("N").ok().and_then(|v| v.parse().ok()).unwrap_or(20000); let mut eps = 0;
    for _ in 0..n {
        let a: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let info = env.step(&a).unwrap();
        if info.terminated || info.truncated { env.reset(); eps += 1; }
    }
    let dt = t.elapsed().as_secs_f64();
    println!("{:.0} env-steps/s, {} episodes, mean len {:.1}", n as f64 / dt, eps, n as f64 / eps.max(1) as f64);
}
