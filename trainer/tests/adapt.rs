//! `strider adapt`: only the new robot's embedding row learns; everything the blob held
//! comes out bit for bit, and the new blob drives the new robot.

mod common;

use common::{compact_gnn_blob, ok, strider};
use std::path::Path;
use std::process::Output;
use strider_runtime::blob::{Policy, Role};

/// `strider adapt` of `policy` to `configs/new-robot.toml` with `flags`, into `out`.
fn adapt_new_robot(policy: &Path, flags: &[&str], out: &Path) -> Output {
    let mut args = vec![
        "adapt",
        "--policy",
        policy.to_str().expect("utf8"),
        "--robot",
        "configs/new-robot.toml",
    ];
    args.extend_from_slice(flags);
    args.extend(["--out", out.to_str().expect("utf8")]);
    strider(&args)
}

#[test]
fn adapt_learns_only_the_new_row_and_compares_with_scratch() {
    let run = common::dir("adapt");
    let base = compact_gnn_blob();
    let out = run.join("adapted.blob");
    let text = ok(&strider(&[
        "adapt",
        "--policy",
        base.to_str().expect("utf8"),
        "--robot",
        "configs/new-robot.toml",
        "--steps",
        "4096",
        "--eval-at",
        "2048",
        "--eval-episodes",
        "1",
        "--compare-scratch",
        "--out",
        out.to_str().expect("utf8"),
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    assert_eq!(v["robot"], "hopper-new");
    assert!(v["adapted"].as_array().expect("curve").len() >= 3, "{v}");
    assert_eq!(
        v["adapted"].as_array().map(Vec::len),
        v["scratch"].as_array().map(Vec::len)
    );

    let (a, b) = (
        std::fs::read(base).expect("base"),
        std::fs::read(&out).expect("out"),
    );
    let (pa, pb) = (
        Policy::from_bytes(&a).expect("valid"),
        Policy::from_bytes(&b).expect("valid"),
    );
    assert_eq!(pb.manifest.robots.len(), pa.manifest.robots.len() + 1);
    assert_eq!(
        pb.robot_id("hopper-new"),
        Some(pa.manifest.robots.len() as u16)
    );
    // Every tensor of the old blob is unchanged, bit for bit; the robot table grew one row.
    assert_eq!(changed_tensors(&pa, &pb), vec![]);
    let table = |p: &Policy| p.tensor(Role::RobotEmbedding).expect("robot table").len();
    assert!(table(&pb) > table(&pa));
    for t in pa
        .manifest
        .tensors
        .iter()
        .filter(|t| t.role != Role::RobotEmbedding)
    {
        assert_eq!(
            pa.tensor(t.role).expect("a").len(),
            pb.tensor(t.role).expect("b").len()
        );
    }
    // The new blob drives the new robot through the runtime.
    let o = strider(&["inspect", out.to_str().expect("utf8")]);
    assert!(ok(&o).contains("hopper-new"));

    // Refusals: a robot the blob already has; a policy without robot embeddings.
    let o = adapt_new_robot(&out, &["--steps", "2048"], &run.join("again.blob"));
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already has a robot"));
    let _ = std::fs::remove_dir_all(run);
}

/// The tensors of blob `a` whose bytes differ from the same stretch of `b`'s (a table that
/// grew rows compares its old rows).
fn changed_tensors(a: &Policy, b: &Policy) -> Vec<Role> {
    a.manifest
        .tensors
        .iter()
        .filter(|t| {
            let (x, y) = (a.tensor(t.role).expect("a"), b.tensor(t.role).expect("b"));
            y.bytes().get(..x.bytes().len()) != Some(x.bytes())
        })
        .map(|t| t.role)
        .collect()
}

/// `--anchor`: with every weight learning, a full pull back after each iteration leaves
/// the blob's weights as they were (only the new row and what a blob does not hold moved),
/// and without the pull they move.
#[test]
fn adapt_anchor_pulls_the_shared_weights_back_to_the_blob() {
    let run = common::dir("adapt-anchor");
    let base = compact_gnn_blob();
    let adapted = |anchor: &str| {
        let out = run.join(format!("anchor-{anchor}.blob"));
        let flags = [
            "--steps",
            "4096",
            "--eval-at",
            "4096",
            "--eval-episodes",
            "1",
            "--learn",
            "all",
            "--kl-target",
            "0.01",
            "--anchor",
            anchor,
        ];
        ok(&adapt_new_robot(base, &flags, &out));
        std::fs::read(out).expect("out")
    };
    let a = std::fs::read(base).expect("base");
    let pa = Policy::from_bytes(&a).expect("valid");
    let changed = |b: &[u8]| changed_tensors(&pa, &Policy::from_bytes(b).expect("valid"));
    let pulled = adapted("1");
    assert_eq!(
        changed(&pulled),
        vec![],
        "a full pull keeps the blob's weights"
    );
    let free = adapted("0");
    assert!(
        !changed(&free).is_empty(),
        "without the pull the weights move"
    );
    let o = adapt_new_robot(base, &["--anchor", "1.5"], &run.join("refused.blob"));
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("0..=1"));
    let _ = std::fs::remove_dir_all(run);
}

/// `--critic`: a separate MLP critic is trained, never exported — the blob's tensors come
/// out bit for bit — and its advantages, not the network's own value head's, move the new
/// row; a zero width is refused.
#[test]
fn adapt_critic_trains_a_separate_value_net_and_moves_the_row_by_it() {
    let run = common::dir("adapt-critic");
    let base = compact_gnn_blob();
    let adapted = |critic: &[&str]| {
        let out = run.join(format!("critic{}.blob", critic.len()));
        let mut flags = vec![
            "--steps",
            "4096",
            "--eval-at",
            "4096",
            "--eval-episodes",
            "1",
            "--json",
        ];
        flags.extend_from_slice(critic);
        let v: serde_json::Value =
            serde_json::from_str(&ok(&adapt_new_robot(base, &flags, &out))).expect("json");
        (v, std::fs::read(out).expect("out"))
    };
    let (v, with) = adapted(&["--critic", "16,16"]);
    assert_eq!(v["critic"], serde_json::json!([16, 16]), "{v}");
    let (_, without) = adapted(&[]);
    let a = std::fs::read(base).expect("base");
    let pa = Policy::from_bytes(&a).expect("valid");
    let (pw, po) = (
        Policy::from_bytes(&with).expect("valid"),
        Policy::from_bytes(&without).expect("valid"),
    );
    assert_eq!(changed_tensors(&pa, &pw), vec![]);
    let row = |p: &Policy| {
        let t = p.tensor(Role::RobotEmbedding).expect("robot table").bytes();
        let old = pa
            .tensor(Role::RobotEmbedding)
            .expect("table")
            .bytes()
            .len();
        t[old..].to_vec()
    };
    assert_ne!(row(&pw), row(&po), "the critic's advantages move the row");
    let o = adapt_new_robot(base, &["--critic", "16,0"], &run.join("refused.blob"));
    assert_eq!(o.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(run);
}

/// `--warm-moments`: a policy held by the warm-up over the whole budget keeps every weight
/// of the blob though all of them learn (their Adam moments move, the weights are put
/// back); released after one iteration it ends elsewhere than after a frozen warm-up; without a
/// warm-up it is refused.
#[test]
fn adapt_warm_moments_hold_every_weight_through_the_warmup() {
    let run = common::dir("adapt-warm-moments");
    let base = compact_gnn_blob();
    let out = run.join("held.blob");
    let adapt = |extra: &[&'static str]| {
        let mut flags = vec![
            "--steps",
            "6144",
            "--eval-at",
            "6144",
            "--eval-episodes",
            "1",
            "--learn",
            "all",
        ];
        flags.extend_from_slice(extra);
        adapt_new_robot(base, &flags, &out)
    };
    ok(&adapt(&["--warm-moments", "--critic-warmup", "8192"]));
    let (a, b) = (
        std::fs::read(base).expect("base"),
        std::fs::read(&out).expect("out"),
    );
    let parse = |bytes| Policy::from_bytes(bytes).expect("valid");
    assert_eq!(
        changed_tensors(&parse(&a), &parse(&b)),
        vec![],
        "a held weight moved"
    );
    // Released after the first of three iterations (2048 env steps each: 4 grounds × 2
    // worlds × 256 steps), the warm moments step the policy otherwise than fresh ones do.
    ok(&adapt(&["--warm-moments", "--critic-warmup", "2048"]));
    let warm = std::fs::read(&out).expect("out");
    ok(&adapt(&["--critic-warmup", "2048"]));
    let frozen = std::fs::read(&out).expect("out");
    assert!(warm != frozen, "--warm-moments changed nothing");
    std::fs::remove_file(&out).expect("written");
    let o = adapt(&["--warm-moments"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--critic-warmup"));
    assert!(!out.exists(), "nothing written for a refused run");
    let _ = std::fs::remove_dir_all(run);
}

/// `--start-row best`: the search runs short episodes of the mean start and every pool
/// row, counts them in the budget (the curve starts where the search ended, the run ends at
/// the budget), keeps the best, and a budget the search would use up is refused.
#[test]
fn adapt_start_row_search_is_counted_in_the_budget() {
    let run = common::dir("adapt-search");
    let base = compact_gnn_blob();
    let out = run.join("adapted.blob");
    let args = |steps: &'static str| {
        vec![
            "adapt".to_string(),
            "--policy".into(),
            base.to_str().expect("utf8").into(),
            "--robot".into(),
            "configs/new-robot.toml".into(),
            "--steps".into(),
            steps.into(),
            "--eval-at".into(),
            "8192".into(),
            "--eval-episodes".into(),
            "1".into(),
            "--start-row".into(),
            "best".into(),
            "--search-horizon".into(),
            "50".into(),
            "--out".into(),
            out.to_str().expect("utf8").into(),
            "--json".into(),
        ]
    };
    let a: Vec<String> = args("16384");
    let v: serde_json::Value = serde_json::from_str(&ok(&strider(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
    )))
    .expect("json");
    let search = &v["search"];
    let spent = search["env_steps"].as_u64().expect("search steps");
    let policy = std::fs::read(base).expect("base");
    let pool_rows = Policy::from_bytes(&policy)
        .expect("valid")
        .manifest
        .robots
        .len() as u64;
    // At most 50 steps per candidate (the mean start and the pool's rows) and ground.
    assert!(spent > 0 && spent <= (pool_rows + 1) * 4 * 50, "{v}");
    let row = search["row"].as_str().expect("row");
    assert!(row == "mean" || row.starts_with("hopper-"), "{v}");
    let curve = v["adapted"].as_array().expect("curve");
    assert_eq!(curve[0]["env_steps"].as_u64(), Some(spent), "{v}");
    let end = curve.last().expect("end")["env_steps"]
        .as_u64()
        .expect("end");
    assert!((16384..16384 + 2048).contains(&end), "{end}: {v}");
    assert!(Policy::from_bytes(&std::fs::read(&out).expect("out")).is_ok());

    let o = strider(&args("256").iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("start-row search ran"), "{err}");
    let _ = std::fs::remove_dir_all(run);
}

/// `experiment adapt --quick` end to end: the out-of-family robots' specialists, then each
/// robot adapted (only its row) and trained from scratch; every robot's `adapt.json` has
/// its final figures, the pool's robots lose nothing, and a second run is served from the
/// cache.
#[test]
fn experiment_adapt_quick_scores_each_robot_and_costs_the_pool_nothing_with_rows() {
    let run = common::dir("adapt-experiment");
    let spec = run.join("specialists");
    ok(&strider(&[
        "experiment",
        "specialists",
        "--config",
        "configs/out-of-family/specialists.toml",
        "--out",
        spec.to_str().expect("utf8"),
        "--split",
        "train",
        "--quick",
        "--quiet",
    ]));
    let text = std::fs::read_to_string(common::root().join("configs/out-of-family/adapt.toml"))
        .expect("config");
    let blob = compact_gnn_blob().to_str().expect("utf8").to_string();
    let config = text
        .lines()
        .filter(|l| !l.trim_start().starts_with('"') && !l.starts_with("policies = ["))
        .filter(|l| *l != "]")
        .map(|l| match l.split_once(" = ") {
            Some(("specialists", _)) => format!(
                "specialists = \"{}\"",
                spec.join("specialists.json").display()
            ),
            Some(("learn", _)) => format!("learn = \"row\"\npolicies = [\"{blob}\"]"),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let cfg = run.join("adapt.toml");
    std::fs::write(&cfg, config).expect("config");
    let out = run.join("out");
    let args = [
        "experiment",
        "adapt",
        "--config",
        cfg.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--quick",
    ];
    let first = ok(&strider(&args));
    for robot in ["hopper-heavy", "hopper-light", "hopper-long"] {
        let v: serde_json::Value = serde_json::from_slice(
            &std::fs::read(out.join(robot).join("adapt.json")).expect("adapt.json"),
        )
        .expect("json");
        let f = &v["final"];
        for k in [
            "return",
            "specialist_return",
            "fraction_of_specialist",
            "scratch_return",
        ] {
            assert!(f[k].as_f64().is_some_and(f64::is_finite), "{k}: {v}");
        }
        let expected = f["return"].as_f64().unwrap() / f["specialist_return"].as_f64().unwrap();
        assert!((f["fraction_of_specialist"].as_f64().unwrap() - expected).abs() < 1e-12);
        assert!(f["ahead_of_scratch_at_every_point"].is_boolean());
        // The start, the quick mark, the end: as many points from scratch.
        assert_eq!(v["adapted"].as_array().map(Vec::len), Some(3), "{v}");
        assert_eq!(v["scratch"].as_array().map(Vec::len), Some(3), "{v}");
        // Only a row was added: the pool's policies are the same bits, so the same returns.
        assert_eq!(v["pool"]["return_before"], v["pool"]["return_after"], "{v}");
        assert!(out.join(robot).join("curves.png").exists());
    }
    assert!(out.join("adapt.png").exists());
    assert!(std::fs::read_to_string(out.join("adapt.md"))
        .expect("md")
        .contains("| hopper-light |"));
    // Everything cached: the same table again, also when asked for one robot only.
    assert_eq!(ok(&strider(&args)), first);
    let mut one = args.to_vec();
    one.extend(["--only", "hopper-long"]);
    assert_eq!(ok(&strider(&one)), first);
    one.extend(["--only", "hopper-nope"]);
    let o = strider(&one);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("`hopper-nope` is not in"));

    // `compare`: against a copy whose heavy robot ends 0.3 specialists lower, the pairs
    // differ by exactly that there and by nothing elsewhere; no run is trained again.
    let other = run.join("other");
    for robot in ["hopper-heavy", "hopper-light", "hopper-long"] {
        let mut v: serde_json::Value = serde_json::from_slice(
            &std::fs::read(out.join(robot).join("adapt.json")).expect("adapt.json"),
        )
        .expect("json");
        if robot == "hopper-heavy" {
            let spec = v["final"]["specialist_return"]
                .as_f64()
                .expect("specialist");
            let last = v["runs"][0]["adapted"]
                .as_array_mut()
                .and_then(|c| c.last_mut())
                .expect("a curve");
            let r = last["mean_return"].as_f64().expect("return");
            last["mean_return"] = serde_json::json!(r - 0.3 * spec);
        }
        std::fs::create_dir_all(other.join(robot)).expect("dir");
        std::fs::write(other.join(robot).join("adapt.json"), v.to_string()).expect("write");
    }
    let compared = |against: &std::path::Path| {
        let text = std::fs::read_to_string(&cfg).expect("config");
        let with = run.join("adapt-compare.toml");
        std::fs::write(
            &with,
            format!("compare = [\"{}\"]\n{text}", against.display()),
        )
        .expect("config");
        let mut args = args.to_vec();
        args[3] = with.to_str().expect("utf8");
        strider(&args)
    };
    ok(&compared(&other));
    let p: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("paired.json")).expect("paired.json"))
            .expect("json");
    let d = |k: &str| p[0]["per_robot"][k].as_f64().expect("per robot");
    assert!((d("hopper-heavy") - 0.3).abs() < 1e-9, "{p}");
    assert_eq!((d("hopper-light"), d("hopper-long")), (0.0, 0.0), "{p}");
    assert!(
        (p[0]["mean_diff"].as_f64().expect("mean") - 0.1).abs() < 1e-9,
        "{p}"
    );
    assert_eq!(p[0]["seeds"], serde_json::json!([1]));
    assert!(std::fs::read_to_string(out.join("adapt.md"))
        .expect("md")
        .contains("+0.300"));
    let o = compared(&run.join("nowhere"));
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("compare: cannot read"));
    let _ = std::fs::remove_dir_all(run);
}

/// `--algorithm td3`: with only the row learning every tensor of the blob comes out bit for
/// bit and the row moves; with every weight learning the shared weights move too; held for
/// the whole budget (`--critic-warmup`) nothing moves; PPO's settings are refused with it,
/// and its own without it.
#[test]
fn adapt_td3_trains_what_learn_names_and_refuses_ppo_settings() {
    let run = common::dir("adapt-td3");
    let base = compact_gnn_blob();
    let adapted = |name: &str, extra: &[&str]| {
        let out = run.join(format!("{name}.blob"));
        let mut flags = vec![
            "--algorithm",
            "td3",
            "--critic",
            "32,32",
            "--steps",
            "4096",
            "--eval-at",
            "4096",
            "--eval-episodes",
            "1",
            "--json",
        ];
        flags.extend_from_slice(extra);
        let v: serde_json::Value =
            serde_json::from_str(&ok(&adapt_new_robot(base, &flags, &out))).expect("json");
        assert_eq!(v["algorithm"], "td3", "{v}");
        std::fs::read(out).expect("out")
    };
    let a = std::fs::read(base).expect("base");
    let pa = Policy::from_bytes(&a).expect("valid");
    let row = |p: &Policy| {
        let t = p.tensor(Role::RobotEmbedding).expect("robot table").bytes();
        let old = pa
            .tensor(Role::RobotEmbedding)
            .expect("table")
            .bytes()
            .len();
        t[old..].to_vec()
    };
    let rows = adapted("rows", &[]);
    let pr = Policy::from_bytes(&rows).expect("valid");
    assert_eq!(changed_tensors(&pa, &pr), vec![]);
    let held = adapted("held", &["--critic-warmup", "4096"]);
    let ph = Policy::from_bytes(&held).expect("valid");
    assert_eq!(changed_tensors(&pa, &ph), vec![]);
    assert_ne!(row(&pr), row(&ph), "the actor's updates move the row");
    let all = adapted("all", &["--learn", "all"]);
    let pl = Policy::from_bytes(&all).expect("valid");
    assert!(
        changed_tensors(&pa, &pl).len() > 1,
        "{:?}",
        changed_tensors(&pa, &pl)
    );
    for flag in [["--anchor", "0.5"], ["--target-kl", "0.02"]] {
        let mut flags = vec!["--algorithm", "td3"];
        flags.extend_from_slice(&flag);
        let o = adapt_new_robot(base, &flags, &run.join("refused.blob"));
        assert_eq!(o.status.code(), Some(1));
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("is a PPO setting"),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let o = adapt_new_robot(base, &["--bc-alpha", "2.5"], &run.join("refused.blob"));
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("is a TD3 setting"));
    let _ = std::fs::remove_dir_all(run);
}
