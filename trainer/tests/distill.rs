//! Distillation from the committed training-split specialists while PPO trains: the
//! teachers are found, pretraining fits them, the gate holds the floor only where the
//! student lags, a run resumes bit for bit, and a bad `[distill]` section is refused before
//! anything is written.

use std::path::{Path, PathBuf};
use strider::checkpoint;
use strider::ppo::PpoConfig;
use strider::train::{train, Method, NetConfig, TrainConfig};

fn specialists() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results/specialists/train")
}

/// Two tasks, a small GNN-embedding student, pretraining for the whole budget, CleanRL's
/// PPO settings.
fn student(iterations: u64) -> TrainConfig {
    let mut cfg = TrainConfig {
        method: Method::GnnEmbedding,
        seed: 3,
        tasks: vec!["hopper-00:ice".into(), "hopper-03:concrete".into()],
        ppo: PpoConfig::cleanrl(),
        net: NetConfig::paper(),
        ..TrainConfig::default()
    };
    cfg.net.hidden = 16;
    cfg.net.rounds = 2;
    cfg.net.head = vec![16];
    cfg.ppo.num_envs = 4;
    cfg.ppo.num_steps = 128;
    cfg.ppo.num_minibatches = 4;
    cfg.ppo.learning_rate = 1e-3;
    cfg.steps = iterations * 4 * 128;
    cfg.distill.teachers = Some(specialists());
    cfg.distill.pretrain_steps = cfg.steps;
    // No floor and no gate: the term decays to 0 over the run unless a test sets them.
    (cfg.distill.floor, cfg.distill.gate) = (0.0, 0.0);
    cfg.distill.log_std = Some(-1.0);
    cfg
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strider-distill-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// `(distill_loss, policy_loss)` per iteration of a run's metrics.
fn losses(dir: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (d, p) = (col("distill_loss"), col("policy_loss"));
    lines
        .map(|l| {
            let v: Vec<f64> = l
                .split(',')
                .map(|x| x.parse().unwrap_or(f64::NAN))
                .collect();
            (v[d], v[p])
        })
        .collect()
}

#[test]
fn pretraining_fits_the_teachers_and_the_log_std_starts_where_set() {
    let dir = temp("fit");
    let mut cfg = student(12);
    // The teacher drives almost every step (its probability falls from 1 to 0.9): the
    // states stay its own, and the loss on them falls.
    cfg.distill.pretrain_steps = 10 * cfg.steps;
    train(cfg.clone(), &dir, false, None, true).expect("trains");
    let l = losses(&dir);
    assert_eq!(l.len(), 12);
    let first = l[0].0;
    let last = l[l.len() - 3..].iter().map(|x| x.0).sum::<f64>() / 3.0;
    assert!(first > 0.0, "the teachers label every sample");
    assert!(last < 0.75 * first, "distillation loss {first} → {last}");
    // PPO's surrogate is off while pretraining: log-std moves only through Adam's zero
    // gradient, i.e. not at all.
    let ck = checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    let s = strider::train::setup(&cfg).expect("setup");
    let at = s.model().layout_log_std();
    assert!(ck.learner.params[at..at + 3].iter().all(|&v| v == -1.0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A finished run: its learner and, with a gate, `metrics.csv`'s `distill_held` column.
struct Trained {
    learner: strider::ppo::Learner,
    held: Vec<usize>,
}

/// Trains `cfg` into a fresh directory.
fn trained(cfg: &TrainConfig, name: &str) -> Trained {
    let dir = temp(name);
    train(cfg.clone(), &dir, false, None, true).expect(name);
    let ck = checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    let text = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let header: Vec<&str> = text.lines().next().expect("header").split(',').collect();
    let held = match header.iter().position(|h| *h == "distill_held") {
        Some(col) => text
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(col).expect("cell").parse().expect("count"))
            .collect(),
        None => Vec::new(),
    };
    let _ = std::fs::remove_dir_all(&dir);
    Trained {
        learner: ck.learner,
        held,
    }
}

#[test]
fn the_gate_holds_the_floor_only_on_lagging_tasks() {
    // Pretraining for 2 of 4 iterations, then PPO; the weight held at 1 where gated.
    let mut cfg = student(4);
    cfg.distill.pretrain_steps = 2 * 4 * 128;
    cfg.distill.floor = 1.0;
    let held = trained(&cfg, "held");
    // A gate above any return the student reaches: every task lags, the run is the held one.
    cfg.distill.gate = 2.0;
    let lagging = trained(&cfg, "lagging");
    assert_eq!(held.learner.params, lagging.learner.params);
    let ema = &lagging.learner.distill_ema;
    assert!(ema.len() == 2 && ema.iter().all(Option::is_some), "{ema:?}");
    assert_eq!(
        lagging.held,
        [2, 2, 2, 2],
        "both tasks held after every iteration"
    );
    // A gate below every return: no task lags once its first episode has ended, and the
    // weight decays to 0 as with no floor at all.
    cfg.distill.gate = 1e-9;
    let released = trained(&cfg, "released");
    let mut plain = cfg.clone();
    (plain.distill.gate, plain.distill.floor) = (0.0, 0.0);
    assert_eq!(
        released.learner.params,
        trained(&plain, "plain").learner.params
    );
    assert_ne!(released.learner.params, held.learner.params);
    // Pretraining holds both; then none once each task has finished an episode.
    assert_eq!(&released.held[..2], [2, 2]);
    assert_eq!(released.held[3], 0, "{:?}", released.held);
    assert!(held.held.is_empty(), "no gate, no column");
}

#[test]
fn a_distilling_run_resumes_bit_for_bit() {
    // Pretraining for 2 of 4 iterations, then PPO with the decaying term; gated, so the
    // resumed part depends on the checkpointed returns of the tasks.
    let mut cfg = student(4);
    cfg.distill.pretrain_steps = 2 * 4 * 128;
    (cfg.distill.floor, cfg.distill.gate) = (1.0, 1e-9);
    let (whole, parts) = (temp("whole"), temp("parts"));
    train(cfg.clone(), &whole, false, None, true).expect("whole run");
    train(cfg.clone(), &parts, false, Some(3), true).expect("first part");
    train(cfg.clone(), &parts, true, None, true).expect("resumed");
    let a = checkpoint::load(&whole.join("checkpoint.json")).expect("a");
    let b = checkpoint::load(&parts.join("checkpoint.json")).expect("b");
    assert_eq!(a.learner.params, b.learner.params);
    let l = losses(&whole);
    assert!(
        l.iter().all(|x| x.0 > 0.0),
        "the term stays on until its decay ends"
    );
    let _ = std::fs::remove_dir_all(&whole);
    let _ = std::fs::remove_dir_all(&parts);
}

#[test]
fn bad_teachers_are_refused_before_the_run_is_written() {
    type Change = Box<dyn Fn(&mut TrainConfig)>;
    let cases: Vec<(Change, &str)> = vec![
        (
            Box::new(|c| c.distill.teachers = Some(PathBuf::from("no/such/dir"))),
            "specialists.json",
        ),
        (
            Box::new(|c| c.tasks = vec!["hopper-00:grass".into()]),
            "no specialist for hopper-00:grass",
        ),
        (Box::new(|c| c.distill.coef = -1.0), "coef"),
        (Box::new(|c| c.distill.log_std = Some(9.0)), "log_std"),
        (Box::new(|c| c.distill.floor = 2.0), "floor"),
        (Box::new(|c| c.distill.gate = 3.0), "gate must lie"),
        (Box::new(|c| c.distill.gate = 0.5), "set a floor"),
    ];
    for (k, (change, expected)) in cases.into_iter().enumerate() {
        let dir = temp(&format!("bad{k}"));
        let mut cfg = student(1);
        change(&mut cfg);
        let err = train(cfg, &dir, false, None, true).expect_err("refused");
        assert!(format!("{err:#}").contains(expected), "{err:#}");
        assert!(!dir.exists(), "nothing written for a refused run");
    }
}
