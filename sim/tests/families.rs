//! Robot families, grounds, the default pool and its splits.

use std::collections::BTreeSet;
use std::path::Path;
use strider_sim::family::{
    hcp_hopper_sampling, load_grounds, sample_variants, Pool, RobotFamily, RobotFamilyFile,
    COURSE_SEGMENT_M,
};
use strider_sim::ground::row_at;

fn data(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data").join(p)
}

#[test]
fn default_pool_has_20_robots_4_grounds_and_disjoint_splits() {
    let pool = Pool::load_default().expect("default pool");
    assert_eq!(pool.family.robots.len(), 20);
    assert_eq!(pool.file.pool_grounds.len(), 4);
    let names: BTreeSet<_> = pool
        .family
        .robots
        .iter()
        .map(|(_, r)| r.name.clone())
        .collect();
    let ids: BTreeSet<_> = pool.family.robots.iter().map(|(id, _)| *id).collect();
    assert_eq!(names.len(), 20);
    assert_eq!(ids, (0..20).collect());
    let train = pool.split("train").expect("train");
    let unseen = pool.split("unseen").expect("unseen");
    assert_eq!(train.len(), 20);
    assert_eq!(unseen.len(), 20);
    let tr: BTreeSet<_> = train.iter().map(|t| t.name.clone()).collect();
    let un: BTreeSet<_> = unseen.iter().map(|t| t.name.clone()).collect();
    assert!(tr.is_disjoint(&un));
    // Every robot appears in training; every pool ground is used by both splits.
    let robots_in_train: BTreeSet<_> = train.iter().map(|t| t.robot_id).collect();
    assert_eq!(robots_in_train, (0..20).collect());
    for split in [&train, &unseen] {
        let grounds: BTreeSet<_> = split.iter().map(|t| t.ground.name.clone()).collect();
        let pool_grounds: BTreeSet<_> = pool.file.pool_grounds.iter().cloned().collect();
        assert_eq!(grounds, pool_grounds);
    }
    // Friction spans at least 0.3 to 2.0 (effective, on the Hopper's foot).
    let foot_mu: Vec<f64> = pool
        .file
        .pool_grounds
        .iter()
        .map(|g| {
            let s = pool
                .grounds
                .iter()
                .find(|x| &x.name == g)
                .expect("ground")
                .surface;
            s.friction_combine.combine(2.0, s.friction)
        })
        .collect();
    let lo = foot_mu.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = foot_mu.iter().cloned().fold(0.0, f64::max);
    assert!(lo <= 0.3 && hi >= 2.0, "{foot_mu:?}");
}

#[test]
fn shipped_family_is_what_its_recorded_seed_generates() {
    let text = std::fs::read_to_string(data("hopper-family.toml")).expect("family file");
    let file: RobotFamilyFile = toml::from_str(&text).expect("parses");
    let sampling = file.sampling.clone().expect("sampling recorded");
    assert_eq!(sampling, hcp_hopper_sampling(sampling.seed));
    let regenerated = sample_variants(&sampling, "hopper", file.robots.len());
    assert_eq!(regenerated, file.robots);
}

#[test]
fn variants_follow_their_overrides_and_keep_ground_clearance() {
    let fam = RobotFamily::load(&data("hopper-family.toml")).expect("family");
    let base_low = fam.base.lowest_point();
    for (_, r) in &fam.robots {
        let v = fam
            .file
            .robots
            .iter()
            .find(|v| v.name == r.name)
            .expect("variant");
        assert!((r.lowest_point() - base_low).abs() < 1e-9, "{}", r.name);
        for (link, o) in &v.links {
            let b = r.bodies.iter().find(|b| &b.name == link).expect("link");
            if let Some(len) = o.length {
                assert!(
                    (b.geoms[0].segment_length() - len).abs() < 1e-9,
                    "{} {link}",
                    r.name
                );
            }
        }
        // Joints stay attached: each child's hinge lies on its parent's geometry line.
        r.validate().expect("valid");
    }
    // Robot 0 is the unmodified base: Gymnasium's Hopper-v5.
    assert_eq!(fam.robots[0].1.bodies, fam.base.bodies);
    // Sampled lengths stay inside the HCP ranges, masses inside ×[0.5, 1.5].
    let s = fam.file.sampling.clone().expect("sampling");
    for v in &fam.file.robots[1..] {
        for (link, o) in &v.links {
            let [mean, half] = s.length[link];
            let len = o.length.expect("length");
            assert!((mean - half..=mean + half).contains(&len));
            let m = o.mass_scale.expect("mass");
            assert!((0.5..=1.5).contains(&m));
        }
    }
}

#[test]
fn terrain_course_resolves_its_segments() {
    let grounds = load_grounds(&data("grounds.toml")).expect("grounds");
    let course = grounds
        .iter()
        .find(|g| g.name == "ice-grass-concrete")
        .expect("course");
    let ice = grounds
        .iter()
        .find(|g| g.name == "ice")
        .expect("ice")
        .surface;
    let grass = grounds
        .iter()
        .find(|g| g.name == "grass")
        .expect("grass")
        .surface;
    let concrete = grounds
        .iter()
        .find(|g| g.name == "concrete")
        .expect("concrete")
        .surface;
    assert_eq!(*course.surface_at(0.5), ice);
    assert_eq!(*course.surface_at(2.5), grass);
    assert_eq!(*course.surface_at(10.0), concrete);
    assert_eq!(course.segment_index_at(3.0), 1);
}

#[test]
fn a_task_on_a_course_reads_each_stretchs_ground_row() {
    let pool = Pool::load_default().expect("pool");
    let id = |n: &str| pool.grounds.iter().find(|g| g.name == n).expect(n).id;

    // `A-B-C` of pool grounds: built, each COURSE_SEGMENT_M long, first stretch's row.
    let t = pool
        .task("hopper-00:concrete-grass-ice")
        .expect("course task");
    assert_eq!(t.ground.name, "concrete-grass-ice");
    assert_eq!(t.ground_id, id("concrete"));
    let stretches: Vec<(f64, &str, u32)> = t
        .course
        .iter()
        .map(|s| (s.x_start, s.ground.as_str(), s.ground_id))
        .collect();
    assert_eq!(
        stretches,
        [
            (f64::NEG_INFINITY, "concrete", id("concrete")),
            (COURSE_SEGMENT_M, "grass", id("grass")),
            (2.0 * COURSE_SEGMENT_M, "ice", id("ice")),
        ]
    );
    let rows: Vec<(f64, u32)> = t.course.iter().map(|s| (s.x_start, s.ground_id)).collect();
    assert_eq!(row_at(&rows, -3.0, 99), id("concrete"));
    assert_eq!(row_at(&rows, 2.0, 99), id("grass"));
    assert_eq!(row_at(&rows, 7.5, 99), id("ice"));
    assert_eq!(row_at(&[], 7.5, 99), 99, "a uniform ground keeps its row");

    // A ground of the file with segments: its first stretch is the pool ground whose
    // surface it has (the shipped course starts on ice).
    let t = pool
        .task("hopper-03:ice-grass-concrete")
        .expect("file course");
    let names: Vec<&str> = t.course.iter().map(|s| s.ground.as_str()).collect();
    assert_eq!(names, ["ice", "grass", "concrete"]);
    assert_eq!(t.ground_id, id("ice"));
    assert!(pool.task("hopper-03:snow").expect("task").course.is_empty());

    // A course with an unknown part is an error naming it.
    let e = pool.task("hopper-00:ice-lava").expect_err("unknown part");
    assert!(e.contains("`lava`"), "{e}");
    assert!(pool.task("hopper-00:lava").is_err());
}

#[test]
fn grounds_change_the_dynamics() {
    // The same robot and actions on ice and on concrete end differently: friction reaches
    // the contacts.
    let pool = Pool::load_default().expect("pool");
    let run = |task: &str| {
        let t = pool.task(task).expect("task");
        let mut env = strider_sim::env::Env::new(&t.robot, &t.ground, Default::default(), 0);
        env.reset();
        let mut x = 0.0;
        for k in 0..120 {
            let a = [
                0.8 * (k as f64 * 0.25).sin(),
                0.8 * (k as f64 * 0.25 + 1.0).sin(),
                0.5,
            ];
            let info = env.step(&a).expect("step");
            x = info.x_position;
            if info.end.is_some() {
                break;
            }
        }
        (env.steps(), x)
    };
    assert_ne!(run("hopper-00:ice"), run("hopper-00:concrete"));
    assert_ne!(run("hopper-00:snow"), run("hopper-00:concrete"));
}

/// An inline robot file carries its skeleton: a Walker2d written out and read back follows
/// the Walker2d's rules, and a Hopper's file needs no `skeleton` key.
#[test]
fn inline_robot_files_keep_their_skeleton() {
    use strider_sim::family::RobotFile;
    use strider_sim::robot::Skeleton;
    for (model, skeleton) in [
        ("walker2d_v5.xml", Skeleton::Walker2d),
        ("half_cheetah.xml", Skeleton::HalfCheetah),
        ("hopper.xml", Skeleton::Hopper),
    ] {
        let robot = strider_sim::mjcf::import_file(&data(&format!("mjcf/{model}")))
            .expect("import")
            .robot;
        assert_eq!(robot.skeleton, skeleton, "{model}");
        let text = toml::to_string(&robot.to_file()).expect("toml");
        assert_eq!(
            text.contains("skeleton"),
            skeleton != Skeleton::Hopper,
            "{text}"
        );
        let back: RobotFile = toml::from_str(&text).expect("parses");
        let desc = back.to_desc(&robot.name, "test").expect("valid");
        assert_eq!(desc.skeleton, skeleton, "{model}");
    }
    let bad = toml::from_str::<RobotFile>("origin = [0, 1]\nbodies = []\nskeleton = \"spider\"");
    assert!(bad.is_err(), "an unknown skeleton is refused");
}

/// The Walker2d and HalfCheetah pools: 20 robots of their skeleton each (robot 00 the
/// unmodified model), the Hopper pool's split pattern, and every robot stepping through a
/// short episode of its own skeleton's rules.
#[test]
fn walker2d_and_half_cheetah_pools_mirror_the_hoppers() {
    use strider_sim::env::{Env, EnvConfig};
    use strider_sim::robot::Skeleton;
    for (pool_file, prefix, skeleton) in [
        ("walker2d-pool.toml", "walker2d", Skeleton::Walker2d),
        (
            "half-cheetah-pool.toml",
            "half-cheetah",
            Skeleton::HalfCheetah,
        ),
    ] {
        let pool = Pool::load(&data(pool_file)).expect("pool");
        assert_eq!(pool.family.robots.len(), 20, "{pool_file}");
        let grounds = ["ice", "snow", "grass", "concrete"];
        let train = pool.split("train").expect("train");
        let unseen = pool.split("unseen").expect("unseen");
        for (i, (t, u)) in train.iter().zip(&unseen).enumerate() {
            assert_eq!(t.name, format!("{prefix}-{i:02}:{}", grounds[i % 4]));
            assert_eq!(u.name, format!("{prefix}-{i:02}:{}", grounds[(i + 2) % 4]));
        }
        let (_, first) = &pool.family.robots[0];
        assert_eq!(first.total_mass(), pool.family.base.total_mass());
        let masses: BTreeSet<u64> = pool
            .family
            .robots
            .iter()
            .map(|(_, r)| (r.total_mass() * 1e6) as u64)
            .collect();
        assert_eq!(masses.len(), 20, "{pool_file}: every variant differs");
        for t in &train {
            assert_eq!(t.robot.skeleton, skeleton, "{}", t.name);
            let mut env = Env::new(&t.robot, &t.ground, EnvConfig::of(&t.robot), 1);
            env.reset();
            let zero = vec![0.0; t.robot.num_joints()];
            for _ in 0..20 {
                let step = env.step(&zero).expect("one action per hinge");
                assert!(step.reward.is_finite(), "{}", t.name);
            }
        }
    }
}

/// A pool of several families: their robots in file order, each family's ids after the
/// previous ones', every skeleton keeping its own rules; a robot name in two families is
/// refused.
#[test]
fn a_pool_of_several_families_concatenates_them() {
    use strider_sim::robot::Skeleton;
    let pool = Pool::load(&data("mixed-pool.toml")).expect("mixed pool");
    let robots = &pool.family.robots;
    assert_eq!(robots.len(), 60);
    let ids: Vec<u32> = robots.iter().map(|(id, _)| *id).collect();
    assert_eq!(ids, (0..60).collect::<Vec<_>>());
    for (first, skeleton) in [
        (0, Skeleton::Hopper),
        (20, Skeleton::Walker2d),
        (40, Skeleton::HalfCheetah),
    ] {
        for (_, r) in &robots[first..first + 20] {
            assert_eq!(r.skeleton, skeleton, "{}", r.name);
        }
    }
    assert_eq!(pool.split("train").expect("train").len(), 60);
    let task = pool.task("walker2d-03:concrete").expect("task");
    assert_eq!(task.robot_id, 23);
    let dir = std::env::temp_dir().join(format!("strider-two-families-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    for f in ["hopper-family.toml", "grounds.toml"] {
        std::fs::copy(data(f), dir.join(f)).expect("copy");
    }
    std::fs::create_dir_all(dir.join("mjcf")).expect("mjcf");
    std::fs::copy(data("mjcf/hopper.xml"), dir.join("mjcf/hopper.xml")).expect("copy");
    let twice = "robots = [\"hopper-family.toml\", \"hopper-family.toml\"]\ngrounds = \"grounds.toml\"\npool_grounds = [\"ice\"]\ntrain = []\nunseen = []\n";
    std::fs::write(dir.join("pool.toml"), twice).expect("write");
    let err = Pool::load(&dir.join("pool.toml")).unwrap_err().to_string();
    assert!(
        err.contains("`hopper-00` is in two of its families"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(dir);
}
