//! `[init] policy`: a run starts from a committed multitask blob — the network, embeddings
//! and normaliser it exports are the blob's until the optimiser moves them — and a blob
//! that does not fit the run is refused before anything is written.

use std::path::{Path, PathBuf};
use strider::ppo::PpoConfig;
use strider::train::{train, Method, NetConfig, TrainConfig};
use strider_runtime::blob::Policy;
use strider_runtime::blob::Role::{ObsMean, ObsVar};
use strider_runtime::model::{forward, Workspace};

/// The committed three-grounds policy of seed 1 (compact GNN-embedding, the shipped pool).
fn blob() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/results/ablations/runs/three-grounds-20m-s1/policy.blob")
}

/// One iteration on one of the blob's tasks with its network sizes, starting from it.
fn fine_tune() -> TrainConfig {
    let mut cfg = TrainConfig {
        method: Method::GnnEmbedding,
        seed: 2,
        tasks: vec!["hopper-05:snow".into()],
        ppo: PpoConfig::cleanrl(),
        net: NetConfig::paper(),
        ..TrainConfig::default()
    };
    (cfg.net.hidden, cfg.net.rounds, cfg.net.head) = (32, 2, vec![32]);
    (cfg.ppo.num_envs, cfg.ppo.num_steps, cfg.ppo.num_minibatches) = (2, 128, 2);
    cfg.steps = 2 * 128;
    cfg.init.policy = Some(blob());
    cfg
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("strider-init-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The blob's deterministic actions on a few observations, for a few robot × ground rows.
fn actions(bytes: &[u8]) -> Vec<f32> {
    let p = Policy::from_bytes(bytes).expect("blob");
    let mut ws = Box::new(Workspace::new());
    let mut out = Vec::new();
    for (k, (robot, ground)) in [(0, 0), (5, 1), (19, 3)].into_iter().enumerate() {
        // Near the normaliser's mean: inside the range the policy was trained on.
        let (mean, var) = (
            p.tensor(ObsMean).expect("mean"),
            p.tensor(ObsVar).expect("var"),
        );
        let obs: Vec<f32> = (0..11)
            .map(|i| mean.get(i) + 0.5 * ((i + k) as f32 * 0.37).sin() * var.get(i).sqrt())
            .collect();
        let mut a = [0.0f32; 3];
        forward(&p, &mut ws, &obs, robot, ground, &mut a).expect("forward");
        out.extend_from_slice(&a);
    }
    out
}

#[test]
fn a_run_starts_from_the_blob() {
    // With a zero learning rate nothing moves: the run exports the blob's policy.
    let dir = temp("same");
    let mut cfg = fine_tune();
    (cfg.ppo.learning_rate, cfg.ppo.anneal_lr) = (0.0, false);
    train(cfg.clone(), &dir, false, None, true).expect("trains");
    let start = std::fs::read(blob()).expect("blob");
    let exported = std::fs::read(dir.join("policy.blob")).expect("exported");
    assert_eq!(actions(&exported), actions(&start));
    let _ = std::fs::remove_dir_all(&dir);
    // It learns from there, and the action noise starts where [init] log_std says.
    let dir = temp("moves");
    let mut cfg = fine_tune();
    cfg.init.log_std = Some(-1.2);
    train(cfg.clone(), &dir, false, None, true).expect("trains");
    let exported = std::fs::read(dir.join("policy.blob")).expect("exported");
    assert_ne!(actions(&exported), actions(&start));
    let ck = strider::checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    let s = strider::train::setup(&cfg).expect("setup");
    let at = s.model().layout_log_std();
    assert!(ck.learner.params[at..at + 3]
        .iter()
        .all(|&v| (v + 1.2).abs() < 0.05));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_blob_that_does_not_fit_is_refused_before_the_run_is_written() {
    type Change = Box<dyn Fn(&mut TrainConfig)>;
    let cases: Vec<(Change, &str)> = vec![
        (
            Box::new(|c| c.init.policy = Some(PathBuf::from("no/such.blob"))),
            "cannot read",
        ),
        (Box::new(|c| c.net.hidden = 16), "is not this model's"),
        (Box::new(|c| c.method = Method::Mlp), "is not this model's"),
        (
            Box::new(|c| {
                c.pool = Some(
                    Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/data/walker2d-pool.toml"),
                );
                c.tasks = vec!["train".into()];
            }),
            "not the run's pool's",
        ),
        (
            Box::new(|c| {
                c.init.policy = None;
                c.init.log_std = Some(-1.0);
            }),
            "needs an [init] policy",
        ),
        (
            Box::new(|c| {
                c.init.policy = None;
                c.init.critic_warmup = Some(256);
            }),
            "critic_warmup needs an [init] policy",
        ),
        (
            Box::new(|c| c.init.warm_moments = true),
            "warm_moments needs an [init] critic_warmup",
        ),
    ];
    for (k, (change, expected)) in cases.into_iter().enumerate() {
        let dir = temp(&format!("bad{k}"));
        let mut cfg = fine_tune();
        change(&mut cfg);
        let err = train(cfg, &dir, false, None, true).expect_err("refused");
        assert!(format!("{err:#}").contains(expected), "{err:#}");
        assert!(!dir.exists(), "nothing written for a refused run");
    }
}

#[test]
fn a_critic_warmup_keeps_the_blobs_policy_while_the_critic_learns() {
    let start = std::fs::read(blob()).expect("blob");
    // A warm-up over the whole run: the blob's policy and σ unchanged, the critic moved,
    // and the KL-adaptive rate left where it starts (a held policy's KL of 0 says nothing).
    let dir = temp("warm");
    let mut cfg = fine_tune();
    cfg.steps *= 2; // two iterations
    cfg.init.log_std = Some(-1.2);
    cfg.init.critic_warmup = Some(cfg.steps);
    cfg.ppo.kl_target = 0.01;
    train(cfg.clone(), &dir, false, None, true).expect("trains");
    let exported = std::fs::read(dir.join("policy.blob")).expect("exported");
    assert_eq!(actions(&exported), actions(&start));
    let ck = strider::checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    assert_eq!(
        ck.learner.adaptive_lr, None,
        "the rate moved while the policy was held"
    );
    let s = strider::train::setup(&cfg).expect("setup");
    let fresh = strider::train::fresh_learner(&s, &cfg).expect("learner");
    let actor = fresh.model.actor_mask();
    let (trained, initial) = (&ck.learner.params, &fresh.learner.params);
    assert!((0..actor.len())
        .filter(|&i| actor[i])
        .all(|i| trained[i] == initial[i]));
    assert!((0..actor.len()).any(|i| !actor[i] && trained[i] != initial[i]));
    let _ = std::fs::remove_dir_all(&dir);
    // A warm-up of the first iteration only: the second moves the policy.
    let dir = temp("warm-then-learn");
    cfg.init.critic_warmup = Some(cfg.steps / 2);
    train(cfg, &dir, false, None, true).expect("trains");
    let exported = std::fs::read(dir.join("policy.blob")).expect("exported");
    assert_ne!(actions(&exported), actions(&start));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The actor's parameters of the checkpoint in `dir` and of the fresh learner of `cfg`
/// (the blob's), and the checkpoint's Adam second moments.
fn actor_before_after(cfg: &TrainConfig, dir: &Path) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let ck = strider::checkpoint::load(&dir.join("checkpoint.json")).expect("checkpoint");
    let s = strider::train::setup(cfg).expect("setup");
    let fresh = strider::train::fresh_learner(&s, cfg).expect("learner");
    let actor = fresh.model.actor_mask();
    let pick = |v: &[f32]| -> Vec<f32> {
        v.iter()
            .zip(&actor)
            .filter(|(_, &a)| a)
            .map(|(&x, _)| x)
            .collect()
    };
    (
        pick(&fresh.learner.params),
        pick(&ck.learner.params),
        pick(&ck.learner.v),
    )
}

#[test]
fn warm_moments_hold_the_policy_and_shrink_its_first_steps() {
    // Held over the whole run: the policy bit for bit, its Adam moments learnt.
    let dir = temp("moments-held");
    let mut cfg = fine_tune();
    cfg.steps *= 2;
    cfg.init.log_std = Some(-1.2);
    cfg.init.critic_warmup = Some(cfg.steps);
    cfg.init.warm_moments = true;
    train(cfg.clone(), &dir, false, None, true).expect("trains");
    let (initial, trained, v) = actor_before_after(&cfg, &dir);
    assert_eq!(initial, trained, "a held parameter moved");
    assert!(
        v.iter().any(|&x| x > 0.0),
        "the held policy's moments stayed at 0"
    );
    let _ = std::fs::remove_dir_all(&dir);
    // Released after the first iteration: the second moves the policy, and by less than
    // the same iteration after a frozen warm-up, whose first Adam steps are about the
    // learning rate on every weight.
    let mean_move = |warm: bool| -> f64 {
        let dir = temp(&format!("moments-{warm}"));
        let mut c = cfg.clone();
        c.init.critic_warmup = Some(cfg.steps / 2);
        c.init.warm_moments = warm;
        train(c.clone(), &dir, false, None, true).expect("trains");
        let (initial, trained, _) = actor_before_after(&c, &dir);
        let _ = std::fs::remove_dir_all(&dir);
        let sum: f64 = initial
            .iter()
            .zip(&trained)
            .map(|(a, b)| (a - b).abs() as f64)
            .sum();
        sum / initial.len() as f64
    };
    let (warm, frozen) = (mean_move(true), mean_move(false));
    assert!(warm > 0.0, "the released policy did not learn");
    assert!(warm < frozen, "warm {warm} against frozen {frozen}");
}
