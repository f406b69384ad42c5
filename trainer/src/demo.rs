//! `strider demo`: the newcomer's tour. For now: one short simulated episode of robot 0 on
//! each ground of the pool, driven by the reference sine actions, and what happened.

use anyhow::Result;
use clap::Args;
use strider_sim::env::{Env, EnvConfig};
use strider_sim::rollout::ReferenceActions;

/// Options of `demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<std::path::PathBuf>,
}

/// Runs the demo.
pub fn run(a: DemoArgs) -> Result<()> {
    let pool = crate::util::load_pool(a.pool.as_deref())?;
    let (_, robot) = &pool.family.robots[0];
    println!(
        "strider demo: robot `{}` ({:.2} kg, {} joints) on each pool ground, open-loop sine actions",
        robot.name,
        robot.total_mass(),
        robot.num_joints()
    );
    println!(
        "{:<12} {:>8} {:>7} {:>9} {:>10}  ended by",
        "ground", "friction", "steps", "return", "distance"
    );
    for gname in &pool.file.pool_grounds {
        let Some(ground) = pool.grounds.iter().find(|g| &g.name == gname) else {
            continue;
        };
        let mut env = Env::new(robot, ground, EnvConfig::default(), 0);
        env.reset();
        let mut ret = 0.0;
        let mut end = "time_limit";
        let mut x = 0.0;
        for t in 0..EnvConfig::default().max_episode_steps {
            let a: Vec<f64> = (0..env.action_dim())
                .map(|k| ReferenceActions::Sine.action(t, k))
                .collect();
            let info = env.step(&a)?;
            ret += info.reward;
            x = info.x_position;
            if let Some(e) = info.end {
                end = e.as_str();
                break;
            }
        }
        println!(
            "{:<12} {:>8.2} {:>7} {:>9.2} {:>9.3}m  {end}",
            ground.name,
            ground.surface.friction,
            env.steps(),
            ret,
            x
        );
    }
    println!("(training, export and hardware-in-the-loop join this demo as they land)");
    Ok(())
}
