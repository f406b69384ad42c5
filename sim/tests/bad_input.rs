//! Bad input gets a clear error naming the file, line and field — never a panic, never a
//! silent skip.

use std::path::{Path, PathBuf};
use strider_sim::family::{load_grounds, FamilyError, Pool, RobotFamily};
use strider_sim::mjcf::{self, MjcfError};

fn tmp(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("strider-bad-input-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write");
    p
}

fn hopper_xml() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mjcf/hopper.xml");
    std::fs::read_to_string(p).expect("hopper.xml")
}

#[test]
fn malformed_toml_names_file_line_and_field() {
    let p = tmp("grounds-bad.toml", "[[ground]]\nname = \"ice\"\nid = 0\nfriction_combine = \"min\"\nfriction = \"slippery\"\nsoftness = { timeconst = 0.02, impedance = [0.9, 0.95, 0.001] }\n");
    let e = load_grounds(&p).expect_err("bad friction");
    let msg = e.to_string();
    assert!(matches!(e, FamilyError::Toml { .. }), "{msg}");
    assert!(
        msg.contains("grounds-bad.toml") && msg.contains("line 5") && msg.contains("friction"),
        "{msg}"
    );

    let p = tmp("grounds-unknown.toml", "[[ground]]\nname = \"ice\"\nid = 0\nfriction_combine = \"min\"\nfriction = 0.3\nfrcition = 0.2\nsoftness = { timeconst = 0.02, impedance = [0.9, 0.95, 0.001] }\n");
    let msg = load_grounds(&p).expect_err("unknown field").to_string();
    assert!(msg.contains("line 6") && msg.contains("frcition"), "{msg}");

    let p = tmp("grounds-syntax.toml", "[[ground]\nname = \"ice\"\n");
    let msg = load_grounds(&p).expect_err("syntax").to_string();
    assert!(msg.contains("line 1"), "{msg}");
}

#[test]
fn invalid_values_are_rejected_with_the_entry_named() {
    let p = tmp("grounds-neg.toml", "[[ground]]\nname = \"tar\"\nid = 0\nfriction_combine = \"min\"\nfriction = -1.0\nsoftness = { timeconst = 0.02, impedance = [0.9, 0.95, 0.001] }\n");
    let msg = load_grounds(&p).expect_err("negative friction").to_string();
    assert!(msg.contains("tar") && msg.contains("friction"), "{msg}");

    let p = tmp("grounds-seg.toml", "[[ground]]\nname = \"course\"\nid = 0\nfriction_combine = \"min\"\nfriction = 1.0\nsoftness = { timeconst = 0.02, impedance = [0.9, 0.95, 0.001] }\nsegments = [{ x_start = 1.0, ground = \"lava\" }]\n");
    let msg = load_grounds(&p)
        .expect_err("unknown segment ground")
        .to_string();
    assert!(msg.contains("lava"), "{msg}");

    let fam = format!("family = \"h\"\n[base]\nmjcf = \"{}\"\n[[robot]]\nname = \"h0\"\nid = 0\n[robot.links.tail]\nlength = 0.3\n", Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mjcf/hopper.xml").display());
    let p = tmp("family-badlink.toml", &fam);
    let msg = RobotFamily::load(&p).expect_err("unknown link").to_string();
    assert!(msg.contains("h0") && msg.contains("tail"), "{msg}");
}

#[test]
fn missing_files_say_which() {
    let e = Pool::load(Path::new("/nonexistent/pool.toml")).expect_err("missing");
    assert!(matches!(e, FamilyError::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/pool.toml"));
    let e = mjcf::import_file(Path::new("/nonexistent/robot.xml")).expect_err("missing");
    assert!(e.to_string().contains("/nonexistent/robot.xml"));
}

#[test]
fn unknown_tasks_list_what_exists() {
    let pool = Pool::load_default().expect("pool");
    let msg = pool.task("hopper-99:ice").expect_err("robot").to_string();
    assert!(
        msg.contains("hopper-99") && msg.contains("hopper-00"),
        "{msg}"
    );
    let msg = pool.task("hopper-00:lava").expect_err("ground").to_string();
    assert!(msg.contains("lava") && msg.contains("snow"), "{msg}");
    assert!(pool.task("hopper-00").is_err());
}

#[test]
fn malformed_mjcf_names_the_line() {
    let e = mjcf::import_str(
        "<mujoco><worldbody><body></worldbody></mujoco>",
        "x.xml",
        "x",
    )
    .expect_err("malformed");
    assert!(matches!(e, MjcfError::Xml { .. }));
    assert!(
        e.to_string().contains("x.xml") && e.to_string().contains("1:"),
        "{e}"
    );

    let bad = hopper_xml().replace("range=\"-150 0\" type=\"hinge\"/>\n        <geom friction=\"0.9\" pos=\"0 0 -0.22500000000000009\"", "range=\"-150 zero\" type=\"hinge\"/>\n        <geom friction=\"0.9\" pos=\"0 0 -0.22500000000000009\"");
    let line = bad
        .lines()
        .position(|l| l.contains("-150 zero"))
        .expect("edited line")
        + 1;
    let e = mjcf::import_str(&bad, "h.xml", "h").expect_err("bad number");
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("h.xml:{line}")) && msg.contains("range") && msg.contains("zero"),
        "{msg}"
    );
}

#[test]
fn unsupported_mjcf_features_are_listed_not_skipped() {
    let bad = hopper_xml()
        .replace(
            "type=\"capsule\"/>\n      <body name=\"thigh\"",
            "type=\"box\"/>\n      <body name=\"thigh\"",
        )
        .replace(
            "<actuator>",
            "<equality><weld body1=\"torso\" body2=\"foot\"/></equality>\n  <actuator>",
        )
        .replace(
            "<joint axis=\"0 -1 0\" name=\"leg_joint\"",
            "<joint axis=\"1 0 0\" name=\"leg_joint\"",
        );
    let e = mjcf::import_str(&bad, "h.xml", "h").expect_err("unsupported");
    let MjcfError::Unsupported { list, .. } = &e else {
        panic!("wrong error: {e}");
    };
    let all = list.join("\n");
    assert!(all.contains("box"), "{all}");
    assert!(all.contains("<equality>"), "{all}");
    assert!(all.contains("not along ±y"), "{all}");
    assert!(list.iter().all(|l| l.contains("line ")), "{all}");
}

/// A free root joint with a motor on it: the report is the unsupported joint, not a motor
/// naming a joint that does not exist.
#[test]
fn a_motor_on_an_unsupported_joint_reports_the_joint() {
    let free = r#"<mujoco>
  <worldbody>
    <geom type="plane" size="10 10 .1"/>
    <body name="torso" pos="0 0 1">
      <joint name="root" type="free"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.4" size="0.05"/>
      <body name="leg" pos="0 0 0">
        <joint name="hip" type="hinge" axis="0 -1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.4" size="0.05"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="root" gear="10"/>
    <motor joint="hip" gear="10"/>
  </actuator>
</mujoco>"#;
    let e = mjcf::import_str(free, "free.xml", "free").expect_err("a free joint");
    let MjcfError::Unsupported { list, .. } = &e else {
        panic!("wrong error: {e}");
    };
    assert!(
        list.iter().any(|l| l.contains("joint type `free`")),
        "{list:?}"
    );
}

/// A file error says what it is once: the reason is in the message, not repeated as its
/// source (`{:#}`-style printing shows both).
#[test]
fn file_errors_state_their_reason_once() {
    use std::error::Error;
    let e = Pool::load(Path::new("/nonexistent/pool.toml")).expect_err("missing");
    assert!(e.source().is_none(), "{e}");
    let e = mjcf::import_file(Path::new("/nonexistent/robot.xml")).expect_err("missing");
    assert!(e.source().is_none(), "{e}");
    assert_eq!(e.to_string().matches("No such file").count(), 1, "{e}");
}

#[test]
fn walker_and_cheetah_import() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/mjcf");
    let w = mjcf::import_file(&dir.join("walker2d_v5.xml")).expect("walker");
    assert_eq!(w.robot.num_joints(), 6);
    // Walker2d-v5's compiled total mass (MuJoCo: capsules at density 1000).
    assert!(
        (w.robot.total_mass() - 23.677).abs() < 0.01,
        "{}",
        w.robot.total_mass()
    );
    let c = mjcf::import_file(&dir.join("half_cheetah.xml")).expect("cheetah");
    assert_eq!(c.robot.num_joints(), 6);
    assert!((c.robot.total_mass() - 14.0).abs() < 1e-9, "settotalmass");
    // Its 10 ms Euler step is the skeleton's own: nothing to note. Another time step is
    // noted (strider keeps the skeleton's).
    assert!(
        !c.notes
            .iter()
            .any(|n| n.contains("timestep") || n.contains("integrator")),
        "{:?}",
        c.notes
    );
    let text = std::fs::read_to_string(dir.join("half_cheetah.xml")).expect("xml");
    let other = std::env::temp_dir().join(format!("strider-cheetah-{}.xml", std::process::id()));
    std::fs::write(
        &other,
        text.replace(r#"timestep="0.01""#, r#"timestep="0.005" integrator="RK4""#),
    )
    .expect("write");
    let o = mjcf::import_file(&other).expect("cheetah at 5 ms");
    let _ = std::fs::remove_file(&other);
    for what in ["timestep 0.005 s", "integrator RK4"] {
        assert!(
            o.notes.iter().any(|n| n.contains(what)),
            "{what}: {:?}",
            o.notes
        );
    }
    // Both also simulate.
    for r in [&w.robot, &c.robot] {
        let mut env = strider_sim::env::Env::new(
            r,
            &strider_sim::ground::GroundDesc::mujoco_default(),
            Default::default(),
            0,
        );
        env.reset();
        for _ in 0..20 {
            env.step(&vec![0.3; r.num_joints()]).expect("step");
        }
        assert!(env.observation().iter().all(|v| v.is_finite()));
    }
}
