use strider_sim::*;
fn main() {
    let imp = mjcf::import_file(std::path::Path::new("sim/data/mjcf/hopper.xml")).unwrap();
    for b in imp.robot.mass_props() { println!("mass {:.6} I {:.6} com {:?}", b.mass, b.inertia, b.com); }
    println!("notes {:?}", imp.notes);
    let mut g = ground::GroundDesc::mujoco_default();
    if let Ok(v) = std::env::var("HZ") { g.surface.softness.timeconst = v.parse().unwrap(); }
    if let Ok(v) = std::env::var("ZETA") { g.surface.restitution = v.parse().unwrap(); }
    let mut env = env::Env::new(&imp.robot, &g, env::EnvConfig::default(), 0);
    let which = std::env::args().nth(1).unwrap_or("sine".into());
    let acts = if which == "sine" { rollout::ReferenceActions::Sine } else { rollout::ReferenceActions::Zero };
    let rows = rollout::run(&mut env, acts, acts.reference_steps());
    std::fs::write(format!("/tmp/{which}.csv"), rollout::to_csv(&rows)).unwrap();
}
