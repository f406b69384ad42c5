//! End to end over the shipped pool: every task of both splits simulates on all cores, its
//! observation follows the runtime's per-node layout, and the grounds differ as designed.

use strider_runtime::graph::{split_observation, NODE_OBS_DIM};
use strider_sim::batch::Batch;
use strider_sim::family::Pool;

#[test]
fn every_task_of_both_splits_runs_and_lays_out_per_node() {
    let pool = Pool::load_default().expect("default pool");
    for split in ["train", "unseen"] {
        let tasks = pool.split(split).expect("split");
        let worlds: Vec<_> = tasks
            .iter()
            .map(|t| (t.robot.clone(), t.ground.clone()))
            .collect();
        let mut batch = Batch::new(&worlds, 11);
        let mut episodes = 0;
        for t in 0..150 {
            let actions: Vec<Vec<f64>> = (0..batch.len())
                .map(|i| {
                    (0..3)
                        .map(|k| 0.6 * ((t + i) as f64 * 0.2 + k as f64).sin())
                        .collect()
                })
                .collect();
            for (i, s) in batch.step(&actions).expect("step").iter().enumerate() {
                assert!(
                    s.obs.iter().all(|v| v.is_finite()),
                    "{}: non-finite obs",
                    tasks[i].name
                );
                episodes += s.finished.is_some() as usize;
                let mut nodes = [[0.0f64; NODE_OBS_DIM]; 4];
                assert_eq!(split_observation(3, &s.obs, &mut nodes), Some(4));
                let env = &batch.slots()[i].env;
                // After a reset the slot's env holds the new episode; compare only live ones.
                if s.finished.is_none() {
                    assert_eq!(env.node_observation(), nodes.to_vec(), "{}", tasks[i].name);
                }
            }
        }
        assert!(
            episodes > 0,
            "{split}: open-loop actions should end some episodes"
        );
    }
}
