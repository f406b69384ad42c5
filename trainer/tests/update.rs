//! The update's two-thread lockstep against the one-thread loop, bit for bit, through the
//! library's training set-up (in process).

use strider::ppo::{Learner, Metrics, PhaseTimes, PpoConfig};
use strider::train::{Method, NetConfig, TrainConfig};

/// `iterations` PPO iterations of a fresh learner for `cfg` on `threads` threads: the
/// learner and the last iteration's metrics.
fn iterate_on(threads: usize, cfg: &TrainConfig, iterations: usize) -> (Learner, Metrics) {
    let (learner, metrics, _) = iterate_timed(threads, cfg, iterations);
    (learner, metrics)
}

/// A two-iteration budget of `method` on the 20 training tasks, one world each running
/// `steps_per_world` steps per iteration, the GNN `width` wide with 2 rounds.
fn small_run(method: Method, seed: u64, steps_per_world: usize, width: usize) -> TrainConfig {
    let mut cfg = TrainConfig {
        method,
        seed,
        ppo: PpoConfig::cleanrl(),
        net: NetConfig::paper(),
        ..TrainConfig::default()
    };
    cfg.ppo.num_envs = 20;
    cfg.ppo.num_steps = steps_per_world;
    cfg.net.hidden = width;
    cfg.net.rounds = 2;
    cfg.net.head = vec![width];
    cfg.steps = (20 * steps_per_world * 2) as u64;
    cfg
}

/// [`iterate_on`] with the update's phases timed (two or more threads).
fn iterate_timed(
    threads: usize,
    cfg: &TrainConfig,
    iterations: usize,
) -> (Learner, Metrics, Option<PhaseTimes>) {
    let s = strider::train::setup(cfg).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut ppo = strider::train::fresh_learner(&s, cfg).expect("learner");
        ppo.phase_times = (threads > 1).then(PhaseTimes::default);
        // The lockstep itself, whatever would measure faster here.
        ppo.update_path = strider::ppo::UpdatePath::TwoThreads;
        let mut last = None;
        for _ in 0..iterations {
            last = Some(ppo.iterate());
        }
        let times = ppo.phase_times;
        (ppo.learner, last.expect("at least one iteration"), times)
    })
}

/// Many tiny updates on two threads (one-chunk minibatches, so the helper has almost
/// nothing to do and finishes first): every minibatch is taken, as on one thread. A
/// helper that signalled "stopped" when it merely finished cut the last step short.
#[test]
fn lockstep_takes_every_minibatch_of_tiny_updates() {
    for minibatches in [1, 2, 3] {
        let mut cfg = TrainConfig {
            method: Method::Mlp,
            seed: 2,
            ppo: PpoConfig::cleanrl(),
            net: NetConfig::paper(),
            ..TrainConfig::default()
        };
        cfg.tasks = vec!["hopper-00:concrete".into()];
        cfg.ppo.num_envs = 1;
        cfg.ppo.num_steps = 48;
        cfg.ppo.num_minibatches = minibatches;
        cfg.ppo.update_epochs = 2;
        cfg.steps = 48 * 40;
        let ((one, _), (two, _)) = (iterate_on(1, &cfg, 40), iterate_on(2, &cfg, 40));
        assert_eq!(one.t, two.t, "{minibatches} minibatches: Adam steps");
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&one.params),
            bits(&two.params),
            "{minibatches} minibatches"
        );
    }
}

/// One PPO iteration (rollout and 320 minibatch steps) from the same start, on one
/// thread (sequential path) and on two (the lockstep helper, both Adam copies): the
/// same parameters, Adam moments and losses, bit for bit. A minibatch count that leaves
/// a last one-chunk minibatch (2040 = 31 × 64 + 56, 56 = 32 + 24) is part of it.
#[test]
fn update_is_the_same_on_one_and_two_threads() {
    let cfg = small_run(Method::GnnEmbedding, 4, 102, 16);
    // The two-thread run times its phases: the stopwatch must not change a bit.
    let run = |threads| {
        let (learner, m, times) = iterate_timed(threads, &cfg, 1);
        ((learner, m.policy_loss, m.value_loss, m.approx_kl), times)
    };
    let ((one, none), (two, times)) = (run(1), run(2));
    assert!(none.is_none(), "one thread has no lockstep to time");
    let times = times.expect("the two-thread update's phases");
    // 2040 samples in minibatches of 2040 / 32 = 63: 32 of them and one of 24, 10 epochs.
    assert_eq!(times.minibatches, 10 * 33, "every minibatch timed");
    for side in times.seconds {
        assert!(side.iter().all(|&s| s >= 0.0) && side[0] > 0.0, "{side:?}");
    }
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one.0.params), bits(&two.0.params), "parameters");
    assert_eq!(bits(&one.0.m), bits(&two.0.m), "Adam first moments");
    assert_eq!(bits(&one.0.v), bits(&two.0.v), "Adam second moments");
    assert_eq!(one.0.t, two.0.t);
    assert_eq!(
        (one.1.to_bits(), one.2.to_bits(), one.3.to_bits()),
        (two.1.to_bits(), two.2.to_bits(), two.3.to_bits()),
        "losses"
    );
}

/// FNV-1a over the bits of `v`: a fingerprint of a parameter vector.
fn fingerprint(v: &[f32]) -> u64 {
    v.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, x| {
        x.to_bits()
            .to_le_bytes()
            .iter()
            .fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
    })
}

/// Two iterations of a small GNN-embedding run and of an MLP run end in committed bits, on
/// two threads, whichever paths the CPU takes: CI runs this once with the AVX-512F paths
/// and once with `STRIDER_PORTABLE=1`, and both must give these fingerprints. (The
/// fingerprints hold for x86-64 CPUs with FMA, where `matrixmultiply` — the portable
/// product — takes its FMA kernel.)
#[test]
fn short_runs_give_the_committed_bits_on_every_path() {
    #[cfg(target_arch = "x86_64")]
    let fma =
        std::arch::is_x86_feature_detected!("fma") && std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let fma = false;
    if !fma {
        eprintln!("skipped: the committed fingerprints are those of an x86-64 CPU with FMA");
        return;
    }
    for (method, want) in [
        (Method::GnnEmbedding, 0x7b7e947d3753227cu64),
        (Method::Mlp, 0x958ca88ac0c9bf5cu64),
    ] {
        let cfg = small_run(method, 5, 51, 32);
        let (learner, _) = iterate_on(2, &cfg, 2);
        let got = fingerprint(&learner.params);
        eprintln!("{method:?}: {got:#018x}");
        assert_eq!(got, want, "{method:?}: parameters after two iterations");
    }
}

/// The KL-adaptive learning rate: each iteration's rate is the previous one's, divided or
/// multiplied by 1.5 as its mean approximate KL left [target / 2, 2 × target], clamped.
#[test]
fn kl_adaptive_rate_follows_the_iterations_kl() {
    let mut cfg = small_run(Method::Mlp, 4, 16, 16);
    cfg.ppo.kl_target = 0.004;
    cfg.ppo.learning_rate = 1e-3;
    cfg.steps = 20 * 16 * 6;
    let s = strider::train::setup(&cfg).unwrap();
    let mut ppo = strider::train::fresh_learner(&s, &cfg).expect("learner");
    let mut expected = 1e-3;
    let mut moved = 0;
    for _ in 0..6 {
        let m = ppo.iterate();
        assert_eq!(m.learning_rate, expected, "iteration {}", m.iteration);
        let next = if m.approx_kl > 2.0 * 0.004 {
            expected / 1.5
        } else if m.approx_kl < 0.5 * 0.004 {
            expected * 1.5
        } else {
            expected
        };
        moved += usize::from(next != expected);
        expected = f64::clamp(next, 1e-5, 1e-2);
    }
    assert!(moved > 0, "the rate never adapted");
    assert_eq!(ppo.learner.adaptive_lr, Some(expected));
}

/// Per-task advantage normalisation changes the update and keeps it the same on one and
/// two threads.
#[test]
fn per_task_advantages_are_the_same_on_one_and_two_threads() {
    let mut cfg = small_run(Method::GnnEmbedding, 5, 24, 16);
    cfg.ppo.task_adv_norm = true;
    cfg.ppo.norm_adv = false;
    let (one, _) = iterate_on(1, &cfg, 2);
    let (two, _) = iterate_on(2, &cfg, 2);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one.params), bits(&two.params));
    cfg.ppo.task_adv_norm = false;
    let (plain, _) = iterate_on(1, &cfg, 2);
    assert_ne!(bits(&one.params), bits(&plain.params));
}

/// Link-fault augmentation changes what the rollout sees (and so the update), and its run
/// is the same on one and two threads.
#[test]
fn link_fault_augmentation_is_seeded_and_changes_the_run() {
    let mut cfg = small_run(Method::GnnEmbedding, 5, 24, 16);
    cfg.ppo.link_drop_pct = 10.0;
    let (one, _) = iterate_on(1, &cfg, 2);
    let (two, _) = iterate_on(2, &cfg, 2);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one.params), bits(&two.params));
    cfg.ppo.link_drop_pct = 0.0;
    let (clean, _) = iterate_on(1, &cfg, 2);
    assert_ne!(bits(&one.params), bits(&clean.params));
}

/// The default update path on two threads measures both paths and switches between them
/// as they measure: the run's bits are the one-thread run's.
#[test]
fn the_measured_path_choice_keeps_the_bits() {
    let mut cfg = small_run(Method::Mlp, 6, 8, 16);
    cfg.steps = 20 * 8 * 20;
    let s = strider::train::setup(&cfg).unwrap();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut ppo = strider::train::fresh_learner(&s, &cfg).expect("learner");
            for _ in 0..20 {
                ppo.iterate();
            }
            (ppo.learner.params, ppo.path_times.seconds())
        })
    };
    let (one, _) = run(1);
    let (auto, seconds) = run(2);
    assert!(
        seconds.iter().all(Option::is_some),
        "both paths measured: {seconds:?}"
    );
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one), bits(&auto));
}

/// `target_kl` stops the update after the epoch whose last minibatch passed it: with a
/// target below any update's KL, one epoch of minibatches (Adam steps) per iteration, the
/// same on one and two threads; with the target off, every epoch.
#[test]
fn target_kl_stops_the_epochs_once_the_kl_passes_it() {
    let mut cfg = small_run(Method::GnnEmbedding, 3, 24, 16);
    cfg.ppo.num_minibatches = 4;
    let (all, m) = iterate_on(1, &cfg, 2);
    assert_eq!(m.epochs, cfg.ppo.update_epochs);
    assert_eq!(all.t, 2 * 4 * cfg.ppo.update_epochs as u64);
    cfg.ppo.target_kl = 1e-12;
    let ((one, m1), (two, m2)) = (iterate_on(1, &cfg, 2), iterate_on(2, &cfg, 2));
    assert_eq!((m1.epochs, m2.epochs), (1, 1));
    assert_eq!(
        (one.t, two.t),
        (2 * 4, 2 * 4),
        "one epoch of 4 minibatches per iteration"
    );
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one.params), bits(&two.params));
}

/// `log_std_min` bounds the action noise after every update: a bound above the fresh
/// network's `log σ` of 0 lifts every joint's to it, and without one the update moves them
/// elsewhere.
#[test]
fn log_std_min_bounds_the_noise_after_each_update() {
    let mut cfg = small_run(Method::GnnEmbedding, 3, 24, 16);
    let s = strider::train::setup(&cfg).unwrap();
    let model = strider::train::fresh_learner(&s, &cfg)
        .expect("learner")
        .model;
    let at = model.layout_log_std()..model.layout_log_std() + model.spec.joints;
    let log_std = |learner: &Learner| learner.params[at.clone()].to_vec();
    let (free, _) = iterate_on(1, &cfg, 1);
    assert!(log_std(&free).iter().all(|&v| v != 0.5));
    cfg.ppo.log_std_min = Some(0.5);
    let (bounded, _) = iterate_on(1, &cfg, 1);
    assert!(
        log_std(&bounded).iter().all(|&v| v == 0.5),
        "{:?}",
        log_std(&bounded)
    );
}
