//! Arbitrary input never panics the importers or the simulator.

use proptest::prelude::*;
use std::path::Path;
use strider_sim::env::{Env, EnvConfig};
use strider_sim::ground::GroundDesc;
use strider_sim::mjcf;

fn hopper_xml() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mjcf/hopper.xml"))
        .expect("hopper.xml")
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn mjcf_importer_never_panics_on_arbitrary_text(text in ".{0,400}") {
        let _ = mjcf::import_str(&text, "fuzz.xml", "fuzz");
    }

    #[test]
    fn mjcf_importer_never_panics_on_mutated_hopper(pos in 0usize..3000, byte in any::<u8>()) {
        let mut bytes = hopper_xml().into_bytes();
        let i = pos % bytes.len();
        bytes[i] = byte;
        if let Ok(text) = String::from_utf8(bytes) {
            // Whatever imports must also simulate without panicking.
            if let Ok(imp) = mjcf::import_str(&text, "fuzz.xml", "fuzz") {
                let mut env = Env::new(&imp.robot, &GroundDesc::mujoco_default(), EnvConfig::default(), 0);
                env.reset();
                for _ in 0..5 {
                    let _ = env.step(&vec![0.5; imp.robot.num_joints()]);
                }
            }
        }
    }

    #[test]
    fn ground_toml_never_panics(text in ".{0,300}") {
        let _ = toml::from_str::<strider_sim::family::GroundFamilyFile>(&text);
    }

    #[test]
    fn any_action_sequence_keeps_the_simulator_standing_up(
        actions in proptest::collection::vec(proptest::array::uniform3(-1e3f64..1e3), 1..60)
    ) {
        let robot = mjcf::import_str(&hopper_xml(), "hopper.xml", "hopper").expect("hopper").robot;
        let mut env = Env::new(&robot, &GroundDesc::mujoco_default(), EnvConfig::default(), 0);
        env.reset();
        for a in &actions {
            let info = env.step(a).expect("finite actions are accepted");
            if info.end.is_some() {
                env.reset();
            }
        }
    }
}
