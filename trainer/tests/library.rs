//! The trainer as a library, in process: a training run into a directory, its checkpoint
//! read back, the blob exported again from it, and evaluated — the same steps the command
//! line takes, without spawning it.

use strider::checkpoint;
use strider::eval::{evaluate, EVAL_SEED};
use strider::files::policy_of;
use strider::model::ObsNorm;
use strider::ppo::{PpoConfig, SkeletonUpdate};
use strider::train::{run_note, setup, train, Method, NetConfig, TrainConfig};

fn tiny_mlp() -> TrainConfig {
    let mut cfg = TrainConfig {
        method: Method::Mlp,
        seed: 7,
        steps: 2 * 4 * 64,
        tasks: vec!["hopper-00:concrete".into()],
        ppo: PpoConfig::cleanrl(),
        net: NetConfig::paper(),
        ..TrainConfig::default()
    };
    cfg.ppo.num_envs = 4;
    cfg.ppo.num_steps = 64;
    cfg.ppo.num_minibatches = 4;
    cfg
}

#[test]
fn a_run_checkpoints_exports_and_evaluates_in_process() {
    let dir = std::env::temp_dir().join(format!("strider-lib-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = tiny_mlp();
    train(cfg.clone(), &dir, false, None, true).expect("trains");

    // The stored configuration is the one given, and the checkpoint is at the budget's end.
    assert_eq!(
        TrainConfig::load(&dir.join("config.toml")).expect("config"),
        cfg
    );
    let ck = checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    assert_eq!(ck.learner.iteration, 2);
    assert_eq!(ck.learner.env_steps, cfg.steps);

    // Exporting the checkpoint's learner again gives the blob the run wrote, bit for bit.
    let s = setup(&cfg).expect("setup");
    let norm: ObsNorm = ck.learner.obs_stat.normaliser(cfg.ppo.obs_clip);
    let again = s
        .model()
        .export(
            &ck.learner.params,
            &norm,
            &s.robots,
            &s.grounds,
            s.skeletons[0].control_period_us,
            &run_note(&cfg, ck.learner.iteration),
        )
        .expect("export");
    let written = std::fs::read(dir.join("policy.blob")).expect("blob");
    assert!(again == written, "the re-exported blob differs");

    // The blob evaluates deterministically: twice the same returns, finite, 1–1000 steps.
    let path = dir.join("policy.blob");
    let policy = policy_of(&path, &written).expect("valid blob");
    let first = evaluate(&policy, &s.tasks, 2, EVAL_SEED).expect("evaluates");
    let second = evaluate(&policy, &s.tasks, 2, EVAL_SEED).expect("evaluates");
    assert_eq!(first.len(), 1);
    let e = &first[0];
    assert_eq!(e.task, "hopper-00:concrete");
    assert!(e.mean_return.is_finite() && (1.0..=1000.0).contains(&e.mean_length));
    assert_eq!(e.mean_return.to_bits(), second[0].mean_return.to_bits());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unknown_tasks_are_errors_not_panics() {
    let mut cfg = tiny_mlp();
    cfg.tasks = vec!["hopper-99:lava".into()];
    let err = match setup(&cfg) {
        Ok(_) => panic!("an unknown task was accepted"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("hopper-99"), "{err}");
}

/// The firmware is looked for where `cargo build --release` in `runtime/firmware` puts it:
/// the workspace's `target/firmware/`, or under `CARGO_TARGET_DIR` when that is set.
#[test]
fn the_firmware_is_found_where_cargo_builds_it() {
    use std::path::Path;
    use strider::hil::firmware_elf;
    let dir = Path::new("/repo/runtime/firmware");
    let tail = "thumbv7em-none-eabihf/release/strider-firmware";
    assert_eq!(
        firmware_elf(dir, None),
        dir.join("../../target/firmware").join(tail)
    );
    assert_eq!(
        firmware_elf(dir, Some(Path::new("/elsewhere/target"))),
        Path::new("/elsewhere/target").join(tail)
    );
}

/// A compact GNN on a Hopper, a Walker2d and a HalfCheetah task of the mixed pool.
fn tiny_mixed() -> TrainConfig {
    let mut cfg = TrainConfig {
        method: Method::GnnEmbedding,
        seed: 5,
        steps: 2 * 6 * 32,
        tasks: vec!["hopper-00:ice,walker2d-01:snow,half-cheetah-02:grass".into()],
        pool: Some(concat!(env!("CARGO_MANIFEST_DIR"), "/../sim/data/mixed-pool.toml").into()),
        ppo: PpoConfig::cleanrl(),
        net: NetConfig::paper(),
        ..TrainConfig::default()
    };
    cfg.net.hidden = 8;
    cfg.net.rounds = 2;
    cfg.net.head = vec![8];
    cfg.ppo.num_envs = 6;
    cfg.ppo.num_steps = 32;
    cfg.ppo.num_minibatches = 2;
    cfg.ppo.update_epochs = 2;
    cfg
}

#[test]
fn one_gnn_trains_on_three_skeletons_resumes_and_drives_each() {
    three_skeletons(0, SkeletonUpdate::Sequential);
}

#[test]
fn the_joint_update_of_three_skeletons_resumes_bit_for_bit() {
    three_skeletons(0, SkeletonUpdate::Joint);
}

#[test]
fn node_embeddings_train_per_skeleton_and_export_one_table_per_graph() {
    three_skeletons(4, SkeletonUpdate::Sequential);
}

/// [`one_gnn_trains_on_three_skeletons_resumes_and_drives_each`] with `node_embed` values
/// of node embedding (a version-4 blob when > 0: one table per graph) and the skeletons'
/// `update`.
fn three_skeletons(node_embed: usize, update: SkeletonUpdate) {
    let tmp = std::env::temp_dir().join(format!(
        "strider-lib-mixed-{node_embed}-{update:?}-{}",
        std::process::id()
    ));
    let (straight, split) = (tmp.join("straight"), tmp.join("split"));
    let _ = std::fs::remove_dir_all(&tmp);
    let mut cfg = tiny_mixed();
    cfg.net.node_embed = node_embed;
    cfg.ppo.skeleton_update = update;
    cfg.ppo.kl_target = 0.01;
    train(cfg.clone(), &straight, false, None, true).expect("trains");
    train(cfg.clone(), &split, false, Some(1), true).expect("first iteration");
    train(cfg.clone(), &split, true, None, true).expect("resumes");

    // Two iterations straight and one + one resumed: the same learners and blob.
    let a = checkpoint::load(&straight.join("checkpoint.json")).expect("checkpoint");
    let b = checkpoint::load(&split.join("checkpoint.json")).expect("checkpoint");
    assert_eq!(a.learner.iteration, 2);
    assert_eq!(a.skeletons.len(), 2, "two further skeletons");
    assert_eq!(
        a.learner.params, b.learner.params,
        "shared parameters differ"
    );
    for (x, y) in a.skeletons.iter().zip(&b.skeletons) {
        assert_eq!(x.learner.obs_stat, y.learner.obs_stat);
        assert_eq!(x.learner.env_steps, 2 * 2 * 32, "two worlds per skeleton");
    }
    let blob = std::fs::read(straight.join("policy.blob")).expect("blob");
    assert!(blob == std::fs::read(split.join("policy.blob")).expect("blob"));

    // The checkpoint exports to the blob the run wrote; the blob holds three graphs, each
    // with its skeleton's normaliser, and drives every task through the runtime.
    let s = setup(&cfg).expect("setup");
    let again = checkpoint::blob_of(&a, &s, cfg.ppo.obs_clip, &run_note(&cfg, 2)).expect("export");
    assert!(again == blob, "the re-exported blob differs");
    let policy = policy_of(&straight.join("policy.blob"), &blob).expect("valid blob");
    assert_eq!(policy.manifest.graph_count(), 3);
    for (g, learner) in std::iter::once(&a.learner)
        .chain(a.skeletons.iter().map(|s| &s.learner))
        .enumerate()
    {
        let view = policy.manifest.graph_view(g).expect("graph");
        assert_eq!(view.obs_dim, learner.obs_stat.mean.len());
        let table = policy.tensor(strider_runtime::blob::Role::NodeEmbedding(g as u8));
        match table {
            Some(t) => assert_eq!(t.len(), view.graph.kinds.len() * node_embed),
            None => assert_eq!(node_embed, 0),
        }
    }
    assert_eq!(policy.format_version(), if node_embed > 0 { 4 } else { 3 });
    let ev = evaluate(&policy, &s.tasks, 1, EVAL_SEED).expect("evaluates");
    let names: Vec<&str> = ev.iter().map(|e| e.task.as_str()).collect();
    assert_eq!(
        names,
        ["hopper-00:ice", "walker2d-01:snow", "half-cheetah-02:grass"]
    );
    assert!(ev
        .iter()
        .all(|e| e.mean_return.is_finite() && e.mean_length >= 1.0));
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn only_the_gnn_trains_across_skeletons() {
    let mut cfg = tiny_mixed();
    cfg.method = Method::Mlp;
    let err = setup(&cfg).err().expect("refused").to_string();
    assert!(
        err.contains("3 skeletons") && err.contains("gnn-embedding"),
        "{err}"
    );
    let mut cfg = tiny_mixed();
    cfg.net.critic = vec![16];
    let err = setup(&cfg).err().expect("refused").to_string();
    assert!(err.contains("critic"), "{err}");
}

/// A pool whose ground file adds `grass-behind`: ice before x = −1000 m, grass after, so
/// every step of an episode is on its grass stretch.
fn pool_with_a_course(dir: &std::path::Path) -> std::path::PathBuf {
    let data = concat!(env!("CARGO_MANIFEST_DIR"), "/../sim/data");
    std::fs::create_dir_all(dir).expect("dir");
    let mut grounds = std::fs::read_to_string(format!("{data}/grounds.toml")).expect("grounds");
    grounds.push_str(
        r#"
[[ground]]
name = "grass-behind"
id = 5
friction_combine = "min"
friction = 0.3
restitution = 0.0
softness = { timeconst = 0.02, impedance = [0.9, 0.95, 0.001] }
segments = [{ x_start = -1000.0, ground = "grass" }]
"#,
    );
    std::fs::write(dir.join("grounds.toml"), grounds).expect("write");
    let pool = format!(
        "robots = \"{data}/hopper-family.toml\"\ngrounds = \"grounds.toml\"\n\
         pool_grounds = [\"ice\", \"snow\", \"grass\", \"concrete\"]\n\
         train = [\"hopper-00:grass\"]\nunseen = [\"hopper-00:snow\"]\n"
    );
    std::fs::write(dir.join("pool.toml"), pool).expect("write");
    dir.join("pool.toml")
}

#[test]
fn on_a_course_the_policy_reads_the_ground_under_the_torso() {
    // Trained on `grass-behind` (first stretch ice, every step on grass), a run reads the
    // grass row throughout: bit for bit the run on grass. Had it kept the first stretch's
    // row, the ice embedding would have driven the grass physics and the runs would differ.
    let tmp = std::env::temp_dir().join(format!("strider-lib-course-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let pool = pool_with_a_course(&tmp);
    let run = |ground: &str| {
        let mut cfg = tiny_mixed();
        cfg.tasks = vec![format!("hopper-00:{ground}")];
        cfg.pool = Some(pool.clone());
        cfg.ppo.num_envs = 2;
        cfg.steps = 2 * 2 * 32;
        let out = tmp.join(ground);
        train(cfg, &out, false, None, true).expect("trains");
        checkpoint::load(&out.join("checkpoint.json")).expect("checkpoint")
    };
    let (grass, course, ice) = (run("grass"), run("grass-behind"), run("ice"));
    assert_eq!(course.learner.params, grass.learner.params);
    assert_ne!(ice.learner.params, grass.learner.params);
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn node_embeddings_past_the_capacity_or_outside_a_gnn_are_refused() {
    let dir = std::env::temp_dir().join(format!("strider-lib-node-{}", std::process::id()));
    let mut wide = tiny_mixed();
    wide.net.node_embed = 33;
    let e = train(wide, &dir, false, None, true).expect_err("too wide");
    assert!(format!("{e}").contains("node_embed"), "{e}");
    let mut mlp = tiny_mlp();
    mlp.net.node_embed = 4;
    let e = train(mlp, &dir, false, None, true).expect_err("not a GNN");
    assert!(format!("{e}").contains("gnn-embedding"), "{e}");
    assert!(!dir.exists(), "a refused run writes nothing");
}

/// `strider train`'s configuration without a file is the measured multitask recipe:
/// configs/gnn-embedding.toml writes it out (with the committed specialists as teachers),
/// and the committed runs of Table I on the default recipe — the `distill-gated-head128-20m`
/// ablation for GNN-embedding, `multitask-recipe-128` for the baselines — were trained with
/// exactly it and their method.
#[test]
fn the_default_configuration_is_the_measured_recipe() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let load = |p: String| TrainConfig::load(std::path::Path::new(&p)).expect(&p);
    let written = load(format!("{root}/configs/gnn-embedding.toml"));
    let mut default = TrainConfig::recipe();
    assert_eq!(default.distill.teachers, None, "no teachers are assumed");
    default.distill.teachers = written.distill.teachers.clone();
    assert_eq!(written, default);
    let runs = [
        (
            Method::GnnEmbedding,
            "ablations/runs/distill-gated-head128-20m",
        ),
        (
            Method::MlpEmbedding,
            "multitask-recipe-128/runs/mlp-embedding",
        ),
        (Method::HcpI, "multitask-recipe-128/runs/hcp-i"),
        (Method::Mlp, "multitask-recipe-128/runs/mlp"),
    ];
    for (method, prefix) in runs {
        for seed in 1..=3 {
            let run = format!("{root}/docs/results/{prefix}-s{seed}");
            let trained = load(format!("{run}/config.toml"));
            let asked = TrainConfig {
                method,
                seed,
                ..default.clone()
            };
            // Compared on what acts on the policy: a GNN run's MLP layers are inert.
            assert_eq!(trained.effective(), asked.effective(), "{run}");
            assert_eq!(trained.snapshots, asked.snapshots, "{run}");
        }
    }
}

/// Settings that cannot act on a run do not make two configurations differ.
#[test]
fn inert_settings_leave_the_effective_configuration_alone() {
    let mut a = tiny_mlp();
    let mut b = a.clone();
    (b.net.hidden, b.net.rounds, b.net.head) = (7, 5, vec![3]);
    b.distill.gate = 0.0;
    assert_ne!(a, b);
    assert_eq!(a.effective(), b.effective(), "no GNN, no teachers");
    b.net.mlp = vec![32];
    assert_ne!(a.effective(), b.effective(), "the MLP's layers act");
    a.method = Method::GnnEmbedding;
    b = a.clone();
    b.net.mlp = vec![32];
    assert_eq!(a.effective(), b.effective(), "the GNN has no MLP layers");
    b.distill.teachers = Some("docs/results/specialists/train".into());
    assert_ne!(a.effective(), b.effective(), "teachers act");
    b = a.clone();
    b.snapshots = 8;
    assert_eq!(
        a.effective(),
        b.effective(),
        "snapshots leave the training alone"
    );
}

/// Snapshots are copies of the run's blob at their iterations and leave the training bit
/// for bit as it is; selection scores each one on the run's tasks and copies the best.
#[test]
fn snapshots_leave_the_training_alone_and_selection_copies_the_best() {
    let dir = std::env::temp_dir().join(format!("strider-lib-snap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = tiny_mlp();
    cfg.steps = 12 * 4 * 64;
    train(cfg.clone(), &dir.join("plain"), false, None, true).expect("train");
    cfg.snapshots = 3;
    let run = dir.join("snap");
    train(cfg.clone(), &run, false, None, true).expect("train");
    let plain = std::fs::read(dir.join("plain/policy.blob")).expect("blob");
    assert_eq!(plain, std::fs::read(run.join("policy.blob")).expect("blob"));
    let snaps = strider::select::snapshots(&run).expect("snapshots");
    let expected: Vec<u64> = (1..=12)
        .filter(|&i| strider::select::is_snapshot(i, 12, 3))
        .collect();
    assert_eq!(snaps.iter().map(|s| s.0).collect::<Vec<_>>(), expected);
    assert_eq!(
        expected,
        [10, 11, 12],
        "every window/k-th of the last quarter"
    );
    assert_eq!(std::fs::read(&snaps[2].1).expect("last"), plain);

    let tasks = setup(&cfg).expect("setup").tasks;
    let reference = strider::score::Specialists::from_returns([(tasks[0].name.clone(), 500.0)]);
    let s = strider::select::select(&run, &tasks, Some(&reference), 2, true).expect("select");
    assert_eq!(s.candidates.len(), 3);
    let best = s
        .candidates
        .iter()
        .map(|c| c.score)
        .fold(f64::NEG_INFINITY, f64::max);
    let chosen = s
        .candidates
        .iter()
        .find(|c| c.iteration == s.selected)
        .expect("chosen");
    assert_eq!(chosen.score, best);
    for c in &s.candidates {
        assert!(
            (c.score - (c.mean_return / 500.0).min(1.2)).abs() < 1e-12,
            "{c:?}"
        );
    }
    let snap = strider::select::snapshot_path(&run, s.selected);
    assert_eq!(
        std::fs::read(run.join("selected.blob")).expect("selected"),
        std::fs::read(snap).expect("snapshot")
    );
    let on_file: strider::select::Selection =
        serde_json::from_slice(&std::fs::read(run.join("selection.json")).expect("json"))
            .expect("selection.json");
    assert_eq!(on_file.selected, s.selected);
    // The scores are those of `strider eval` at the selection's own episode seeds.
    let bytes = std::fs::read(run.join("selected.blob")).expect("blob");
    let policy = policy_of(&run.join("selected.blob"), &bytes).expect("policy");
    let ev = evaluate(&policy, &tasks, 2, strider::select::SELECT_SEED).expect("eval");
    assert_eq!(ev[0].mean_return, chosen.mean_return);
    // A task without a specialist's return is refused; a run without snapshots is named.
    let other = strider::score::Specialists::from_returns([("hopper-01:snow".to_string(), 1.0)]);
    let err = strider::select::select(&run, &tasks, Some(&other), 2, true).unwrap_err();
    assert!(err.to_string().contains("hopper-00:concrete"), "{err}");
    let err = strider::select::select(&dir.join("plain"), &tasks, None, 2, true).unwrap_err();
    assert!(err.to_string().contains("snapshots"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A small GNN-embedding on two tasks with embedding dropout `p`.
fn dropout_run(p: f64) -> TrainConfig {
    let mut cfg = TrainConfig {
        method: Method::GnnEmbedding,
        seed: 4,
        tasks: vec!["hopper-00:ice,hopper-03:concrete".into()],
        ppo: PpoConfig {
            num_envs: 4,
            num_steps: 64,
            num_minibatches: 2,
            update_epochs: 2,
            embed_dropout: p,
            ..PpoConfig::cleanrl()
        },
        ..TrainConfig::default()
    };
    (cfg.net.hidden, cfg.net.rounds, cfg.net.head) = (8, 2, vec![8]);
    cfg.steps = 3 * 4 * 64;
    cfg
}

/// Embedding dropout adds an `any` row to each table: with p = 1 every sample reads them,
/// so no gradient reaches the tasks' rows; with p = 0.5 the run differs from p = 0, resumes
/// bit for bit and exports the rows by name; bad values are refused.
#[test]
fn embedding_dropout_trains_the_any_rows() {
    let dir = std::env::temp_dir().join(format!("strider-lib-dropout-{}", std::process::id()));
    let params = |cfg: &TrainConfig, name: &str| {
        let d = dir.join(name);
        train(cfg.clone(), &d, false, None, true).expect("trains");
        checkpoint::load(&d.join("checkpoint.json"))
            .expect("checkpoint")
            .learner
            .params
    };
    let cfg = dropout_run(1.0);
    let s = setup(&cfg).expect("setup");
    assert_eq!(s.robots.last().map(String::as_str), Some("any"));
    assert_eq!(s.grounds.last().map(String::as_str), Some("any"));
    let start = strider::train::fresh_learner(&s, &cfg)
        .expect("learner")
        .learner
        .params;
    let end = params(&cfg, "all");
    let m = s.model();
    let (any_robot, any_ground) = (s.robots.len() - 1, s.grounds.len() - 1);
    for (robot, ground) in [(0, 0), (3, 3)] {
        assert_eq!(
            end[m.robot_row(robot)],
            start[m.robot_row(robot)],
            "robot {robot}"
        );
        assert_eq!(
            end[m.ground_row(ground)],
            start[m.ground_row(ground)],
            "ground {ground}"
        );
    }
    assert_ne!(end[m.robot_row(any_robot)], start[m.robot_row(any_robot)]);
    assert_ne!(
        end[m.ground_row(any_ground)],
        start[m.ground_row(any_ground)]
    );

    let half = dropout_run(0.5);
    let whole = params(&half, "half");
    assert_ne!(whole, params(&dropout_run(0.0), "off"));
    let parts = dir.join("parts");
    train(half.clone(), &parts, false, Some(1), true).expect("first part");
    train(half.clone(), &parts, true, None, true).expect("resumed");
    let resumed = checkpoint::load(&parts.join("checkpoint.json")).expect("checkpoint");
    assert_eq!(resumed.learner.params, whole);
    let blob = std::fs::read(parts.join("policy.blob")).expect("blob");
    let policy = strider_runtime::blob::Policy::from_bytes(&blob).expect("parses");
    assert_eq!(policy.robot_id("any"), Some(any_robot as u16));
    assert_eq!(policy.ground_id("any"), Some(any_ground as u16));
    // Evaluated as a robot that is told neither its robot nor its ground; a blob without
    // the rows says so.
    use strider::eval::{evaluate_rows, Rows};
    let told = evaluate_rows(&policy, &s.tasks, 1, EVAL_SEED, Rows::Task).expect("task rows");
    let blind = evaluate_rows(&policy, &s.tasks, 1, EVAL_SEED, Rows::Any).expect("any rows");
    assert!(blind.iter().all(|e| e.mean_return.is_finite()));
    assert_ne!(told[0].mean_return, blind[0].mean_return);
    let off = std::fs::read(dir.join("off/policy.blob")).expect("blob");
    let off = strider_runtime::blob::Policy::from_bytes(&off).expect("parses");
    let err = evaluate_rows(&off, &s.tasks, 1, EVAL_SEED, Rows::AnyGround).expect_err("no row");
    assert!(format!("{err:#}").contains("embed_dropout"), "{err:#}");

    for (p, method, expected) in [
        (1.5, Method::GnnEmbedding, "must lie in [0, 1]"),
        (-0.1, Method::GnnEmbedding, "must lie in [0, 1]"),
        (0.5, Method::Mlp, "method mlp has none"),
    ] {
        let mut bad = dropout_run(p);
        bad.method = method;
        let d = dir.join("bad");
        let err = train(bad, &d, false, None, true).expect_err("refused");
        assert!(format!("{err:#}").contains(expected), "{err:#}");
        assert!(!d.exists(), "nothing written for a refused run");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
