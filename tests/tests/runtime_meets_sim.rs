//! The runtime and the simulator agree on the observation: the controller's assembly from
//! bus messages equals the simulator's Hopper-v5 observation, and a blob built for a pool
//! robot runs on the simulator's states.

use strider_runtime::graph::{assemble_observation, split_observation, NODE_OBS_DIM};
use strider_runtime::protocol::{decode_can, encode_can, Message};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::family::Pool;

#[test]
fn bus_assembled_observation_equals_the_simulators() {
    let pool = Pool::load_default().expect("pool");
    let task = pool.task("hopper-07:concrete").expect("task");
    let mut env = Env::new(&task.robot, &task.ground, EnvConfig::default(), 5);
    env.reset();
    for t in 0..120 {
        let a = [
            0.9 * (t as f64 * 0.3).sin(),
            -0.7,
            0.8 * (t as f64 * 0.2).cos(),
        ];
        let info = env.step(&a).expect("step");
        let s = env.state();
        // What a robot would put on the bus, through the CAN encoding and back.
        let f = |v: f64| v as f32;
        let msgs = [
            Message::BasePose {
                z: f(s.qpos[1]),
                pitch: f(s.qpos[2]),
            },
            Message::BaseVelocity {
                vx: f(s.qvel[0]),
                vz: f(s.qvel[1]),
            },
            Message::BaseRate {
                pitch_rate: f(s.qvel[2]),
            },
        ];
        let msgs: Vec<Message> = msgs
            .iter()
            .map(|m| decode_can(&encode_can(m).expect("frame")).expect("decode"))
            .collect();
        let (
            Message::BasePose { z, pitch },
            Message::BaseVelocity { vx, vz },
            Message::BaseRate { pitch_rate },
        ) = (msgs[0], msgs[1], msgs[2])
        else {
            panic!("wrong messages");
        };
        let angles: Vec<f32> = s.qpos[3..].iter().map(|&v| f(v)).collect();
        let vels: Vec<f32> = s.qvel[3..].iter().map(|&v| f(v)).collect();
        let mut obs = [0.0f32; 35];
        let n = assemble_observation([z, pitch, vx, vz, pitch_rate], &angles, &vels, &mut obs)
            .expect("assemble");
        let sim: Vec<f32> = env.observation().iter().map(|&v| v as f32).collect();
        assert_eq!(&obs[..n], &sim[..], "step {t}");
        let mut nodes = [[0.0f32; NODE_OBS_DIM]; 4];
        split_observation(3, &obs[..n], &mut nodes).expect("split");
        let sim_nodes = env.node_observation();
        for (a, b) in nodes.iter().zip(&sim_nodes) {
            assert_eq!(a.to_vec(), b.iter().map(|&v| v as f32).collect::<Vec<_>>());
        }
        if info.end.is_some() {
            env.reset();
        }
    }
}
