//! `strider experiment … --quick`: the paper's two experiments end to end (training, blobs,
//! evaluation, tables, figures), and resuming them.

mod common;

use common::{ok, strider, temp_dir};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    temp_dir(&format!("exp-{name}"))
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).expect("written")).expect("json")
}

#[test]
fn multitask_and_transfer_quick_write_the_tables_and_figures_and_resume() {
    let mt = dir("multitask");
    let mts = mt.to_str().expect("utf8");
    let args = [
        "experiment",
        "multitask",
        "--config",
        "configs/paper-multitask.toml",
        "--out",
        mts,
        "--quick",
        "--quiet",
    ];
    let table = ok(&strider(&args));
    assert!(table.contains("Ratio.Avg"), "{table}");
    let t1 = json(&mt.join("table1.json"));
    let methods = t1["methods"].as_array().expect("methods");
    assert_eq!(methods.len(), 4);
    for m in methods {
        let r = m["ratio_avg"]["mean"].as_f64().expect("ratio");
        assert!(r > 0.0 && r <= 1.0, "{m}");
        assert_eq!(m["seeds"].as_array().expect("seeds").len(), 3);
        let b = m["avg_bottom5"]["mean"].as_f64().expect("b5");
        let t = m["avg_top5"]["mean"].as_f64().expect("t5");
        assert!(b <= t, "{m}");
    }
    for f in [
        "table1.md",
        "fig4.png",
        "fig5.png",
        "experiment.toml",
        "progress.json",
    ] {
        assert!(mt.join(f).exists(), "{f}");
    }
    for run in ["gnn-embedding-s1", "mlp-s3", "hcp-i-s2", "mlp-embedding-s1"] {
        assert!(
            mt.join("runs").join(run).join("policy.blob").exists(),
            "{run}"
        );
    }
    // The compressed metrics a clean clone has draw the same figures without the plain ones.
    let fig4 = std::fs::read(mt.join("fig4.png")).expect("fig4");
    for entry in std::fs::read_dir(mt.join("runs")).expect("runs") {
        let run = entry.expect("run").path();
        assert!(run.join("metrics.csv.gz").exists(), "{}", run.display());
        std::fs::remove_file(run.join("metrics.csv")).expect("plain metrics");
    }
    std::fs::remove_file(mt.join("fig4.png")).expect("fig4");
    // Again: everything is there, nothing retrains, the same table comes out.
    let again = strider(&args);
    let err = String::from_utf8_lossy(&again.stderr).into_owned();
    assert_eq!(ok(&again), table);
    assert!(
        err.contains("not trained again") && !err.contains("trained gnn-embedding for"),
        "{err}"
    );
    assert_eq!(std::fs::read(mt.join("fig4.png")).expect("redrawn"), fig4);

    // Transfer, reusing those runs: seen and unseen per method. A run is found by its
    // configuration, whatever its directory's name.
    std::fs::rename(mt.join("runs/mlp-s1"), mt.join("runs/a-variant-s1")).expect("renamed");
    let tr = dir("transfer");
    let out = ok(&strider(&[
        "experiment",
        "transfer",
        "--config",
        "configs/paper-transfer.toml",
        "--out",
        tr.to_str().expect("utf8"),
        "--runs-from",
        mts,
        "--quick",
        "--quiet",
    ]));
    assert!(out.contains("unseen"), "{out}");
    let t2 = json(&tr.join("table2.json"));
    let rows = t2["methods"].as_array().expect("methods");
    assert_eq!(rows.len(), 4, "the paper's four methods");
    for r in rows {
        // Each robot trains on one ground: four routes, five unseen tasks each.
        let routes = r["unseen"]["per_route"].as_object().expect("per_route");
        assert_eq!(routes.len(), 4, "{routes:?}");
        assert!(routes.contains_key("ice → grass"), "{routes:?}");
        let ratio = r["unseen"]["sns_ratio_to_seen"].as_f64().expect("ratio");
        let (u, s) = (
            r["unseen"]["sns_mean"]["mean"].as_f64().expect("unseen"),
            r["seen"]["sns_mean"]["mean"].as_f64().expect("seen"),
        );
        assert!((ratio - u / s).abs() < 1e-9, "{ratio} {u} {s}");
        for split in ["seen", "unseen"] {
            assert!(r[split]["mean_return"]["mean"]
                .as_f64()
                .expect("return")
                .is_finite());
            assert!(r[split]["mean_length"]["mean"].as_f64().expect("length") >= 1.0);
        }
        assert_eq!(
            r["unseen"]["seeds"][0]["tasks"]
                .as_array()
                .expect("tasks")
                .len(),
            20
        );
    }
    assert!(!tr.join("runs/mlp-s1").exists(), "reused, not retrained");
    assert!(tr.join("table2.md").exists());
    let _ = std::fs::remove_dir_all(mt);
    let _ = std::fs::remove_dir_all(tr);
}

/// `[net_by_method]`: a method's runs take its keys over `[net]`'s while the others keep
/// `[net]`'s; keys for a method the experiment does not run, or that `[net]` does not
/// have, are refused before anything trains.
#[test]
fn net_by_method_sets_one_methods_network_and_refuses_what_fits_none() {
    let base = std::fs::read_to_string(common::root().join("configs/paper-transfer.toml"))
        .expect("config");
    let d = dir("net-by-method");
    let first_run = |methods: &str, extra: &str| {
        let text = base.replace(
            "methods = [\"gnn-embedding\", \"mlp-embedding\", \"mlp\", \"hcp-i\"]",
            &format!("methods = {methods}"),
        ) + extra;
        let cfg = d.join("experiment.toml");
        std::fs::create_dir_all(&d).expect("dir");
        std::fs::write(&cfg, text).expect("config");
        let out = d.join("out");
        let _ = std::fs::remove_dir_all(&out);
        let o = strider(&[
            "experiment",
            "transfer",
            "--config",
            cfg.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
            "--quick",
            "--stop-after-iterations",
            "1",
            "--quiet",
        ]);
        let run =
            |name: &str| std::fs::read_to_string(out.join("runs").join(name).join("config.toml"));
        (o, run("mlp-s1"), run("gnn-embedding-s1"))
    };
    let critic = "\n[net_by_method.mlp]\ncritic = [8]\n";
    let (_, mlp, _) = first_run("[\"mlp\", \"gnn-embedding\"]", critic);
    assert!(mlp.expect("mlp-s1").contains("critic = [8]"));
    let (_, _, gnn) = first_run("[\"gnn-embedding\", \"mlp\"]", critic);
    let gnn = gnn.expect("gnn-embedding-s1");
    assert!(!gnn.contains("critic = [8]"), "{gnn}");
    for (methods, extra, says) in [
        ("[\"gnn-embedding\"]", critic, "names no method"),
        (
            "[\"mlp\"]",
            "\n[net_by_method.mlp]\nwidth = 3\n",
            "[net_by_method.mlp]",
        ),
    ] {
        let (o, mlp, gnn) = first_run(methods, extra);
        assert_eq!(o.status.code(), Some(1));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{err}");
        assert!(mlp.is_err() && gnn.is_err(), "nothing trained");
    }
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn a_foreign_run_directory_is_refused_untouched() {
    let d = dir("foreign");
    let ds = d.to_str().expect("utf8");
    ok(&strider(&[
        "experiment",
        "multitask",
        "--config",
        "configs/paper-multitask.toml",
        "--out",
        ds,
        "--quick",
        "--quiet",
    ]));
    let before = std::fs::read(d.join("runs/gnn-embedding-s1/config.toml")).expect("config");
    // The same output with another budget: refused, nothing touched.
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper-multitask.toml"),
    )
    .expect("config");
    let other = d.with_extension("toml");
    std::fs::write(&other, text.replace("steps = 8192", "steps = 4096")).expect("write");
    let o = strider(&[
        "experiment",
        "multitask",
        "--config",
        other.to_str().expect("utf8"),
        "--out",
        ds,
        "--quick",
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("another configuration"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        std::fs::read(d.join("runs/gnn-embedding-s1/config.toml")).expect("config"),
        before
    );
    // A training config is not an experiment config: a clear error.
    let o = strider(&[
        "experiment",
        "transfer",
        "--config",
        "configs/hopper-mlp.toml",
        "--out",
        ds,
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let _ = std::fs::remove_file(other);
    let _ = std::fs::remove_dir_all(d);
}

/// An experiment that asks for snapshots trains a run that finished without them again —
/// the same run, its final blob bit for bit — and then evaluates the selected snapshots.
#[test]
fn a_run_finished_without_snapshots_trains_again_to_keep_them() {
    let d = dir("snapshots");
    let ds = d.to_str().expect("utf8");
    let run = |config: &str| {
        strider(&[
            "experiment",
            "multitask",
            "--config",
            config,
            "--out",
            ds,
            "--quick",
            "--quiet",
        ])
    };
    ok(&run("configs/paper-multitask.toml"));
    let blob = d.join("runs/gnn-embedding-s1/policy.blob");
    let before = std::fs::read(&blob).expect("blob");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper-multitask.toml"),
    )
    .expect("config");
    let selected = d.with_extension("toml");
    std::fs::write(
        &selected,
        format!("snapshots = 2\nexport = \"selected\"\n{text}"),
    )
    .expect("write");
    let o = run(selected.to_str().expect("utf8"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("training it again to keep them"), "{err}");
    assert_eq!(std::fs::read(&blob).expect("blob"), before);
    let r = d.join("runs/gnn-embedding-s1");
    assert!(r.join("selected.blob").exists() && r.join("selection.json").exists());
    assert!(r.join("eval-selected-train.json").exists());
    let _ = std::fs::remove_file(selected);
    let _ = std::fs::remove_dir_all(d);
}

/// Specialists, quick, on the unseen split: one run per task and seed, the tables, and a
/// second invocation that trains nothing (every run finished, every evaluation cached).
#[test]
fn specialists_quick_train_one_policy_per_task_and_resume() {
    let sp = dir("specialists");
    let sps = sp.to_str().expect("utf8");
    let args = [
        "experiment",
        "specialists",
        "--config",
        "configs/specialists.toml",
        "--out",
        sps,
        "--split",
        "unseen",
        "--quick",
        "--quiet",
    ];
    let table = ok(&strider(&args));
    assert!(table.contains("hopper-00:grass"), "{table}");
    let v = json(&sp.join("specialists.json"));
    let tasks = v["tasks"].as_array().expect("tasks");
    assert_eq!(tasks.len(), 20);
    for t in tasks {
        assert_eq!(t["split"], "unseen", "{t}");
        assert_eq!(t["seeds"].as_array().expect("seeds").len(), 2, "{t}");
        assert!(
            t["mean_return"]["mean"]
                .as_f64()
                .is_some_and(f64::is_finite),
            "{t}"
        );
    }
    assert_eq!(v["meta"]["quick"], true);
    let again = strider(&args);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{err}");
    assert!(
        !err.lines()
            .any(|l| l.starts_with("trained") && !l.contains("for 0 env steps")),
        "a finished run was trained again: {err}"
    );
    assert!(
        json(&sp.join("specialists.json"))["tasks"] == v["tasks"],
        "the same evaluations"
    );
    // A committed result has no checkpoint: its final blob says it is finished.
    let run = sp.join("runs").join("hopper-00_grass-s1");
    std::fs::remove_file(run.join("checkpoint.json")).expect("checkpoint");
    let blob = std::fs::read(run.join("policy.blob")).expect("blob");
    let o = ok(&strider(&args));
    assert!(o.contains("hopper-00:grass"), "{o}");
    assert!(
        std::fs::read(run.join("policy.blob")).expect("blob") == blob,
        "retrained"
    );
    assert!(!run.join("checkpoint.json").exists(), "retrained");
    // A task list of its own: a split's finished run is reused, a task of neither split
    // trained and labelled `other`.
    let listed = dir("specialists-listed");
    let o = strider(&[
        "experiment",
        "specialists",
        "--config",
        "configs/specialists.toml",
        "--out",
        listed.to_str().expect("utf8"),
        "--tasks",
        "hopper-00:grass,hopper-01:ice",
        "--runs-from",
        sps,
        "--quick",
        "--quiet",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let v = json(&listed.join("specialists.json"));
    let splits: Vec<(&str, &str)> = v["tasks"]
        .as_array()
        .expect("tasks")
        .iter()
        .map(|t| {
            (
                t["task"].as_str().unwrap_or(""),
                t["split"].as_str().unwrap_or(""),
            )
        })
        .collect();
    assert_eq!(
        splits,
        [("hopper-00:grass", "unseen"), ("hopper-01:ice", "other")]
    );
    assert!(
        !listed.join("runs").join("hopper-00_grass-s1").exists(),
        "reused, not trained"
    );
    assert!(listed.join("runs").join("hopper-01_ice-s1").exists());
    // Each seed's run is recorded relative to the table, so a reused run is found as a
    // teacher where it lies.
    let first_run = v["tasks"][0]["seeds"][0]["run"].as_str().unwrap_or("");
    assert!(
        first_run.starts_with("../") && first_run.ends_with("/runs/hopper-00_grass-s1"),
        "{first_run}"
    );
    assert_eq!(v["tasks"][1]["seeds"][0]["run"], "runs/hopper-01_ice-s1");
    let tasks = ["hopper-00:grass".to_string(), "hopper-01:ice".to_string()];
    let teachers = strider::distill::load_teachers(&listed, &tasks).expect("teachers");
    assert_eq!(teachers.len(), 2);
    let _ = std::fs::remove_dir_all(listed);
    let _ = std::fs::remove_dir_all(sp);
}

/// Fine-tuned specialists, quick: each task's run starts from the committed multitask blob
/// its config names and is a GNN-embedding policy, usable as a teacher like any other
/// specialist.
#[test]
fn finetuned_specialists_start_from_the_multitask_blob() {
    for (config, start) in [
        (
            "finetuned-specialists.toml",
            "three-grounds-20m-s2/policy.blob",
        ),
        (
            "refined-specialists.toml",
            "distill-head64-20m-s2/policy.blob",
        ),
    ] {
        let sp = dir(&format!("finetuned-{config}"));
        let sps = sp.to_str().expect("utf8");
        let config = format!("configs/{config}");
        let args = [
            "experiment",
            "specialists",
            "--config",
            &config,
            "--out",
            sps,
            "--tasks",
            "hopper-05:snow,hopper-05:grass",
            "--quick",
            "--quiet",
        ];
        let table = ok(&strider(&args));
        assert!(table.contains("hopper-05:grass"), "{table}");
        let run = sp.join("runs").join("hopper-05_snow-s1");
        let written = std::fs::read_to_string(run.join("config.toml")).expect("config");
        assert!(written.contains(start), "{config}: {written}");
        let listed = json(&sp.join("specialists.json"));
        assert_eq!(listed["tasks"].as_array().map(Vec::len), Some(2));
        let tasks = ["hopper-05:snow".to_string(), "hopper-05:grass".to_string()];
        let teachers = strider::distill::load_teachers(&sp, &tasks).expect("teachers");
        let blob = strider_runtime::blob::Policy::from_bytes(&teachers[0].blob).expect("blob");
        assert_eq!(
            blob.manifest.robots.len(),
            20,
            "{config}: a multitask network's tables"
        );
        let _ = std::fs::remove_dir_all(sp);
    }
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn ablations_quick_score_every_variant_against_the_specialists_and_the_baseline() {
    let ab = dir("ablations");
    let abs = ab.to_str().expect("utf8");
    let args = |extra: &[&str]| {
        let mut v = vec![
            "experiment",
            "ablations",
            "--config",
            "configs/ablations.toml",
            "--out",
            abs,
            "--quick",
            "--quiet",
        ];
        v.extend_from_slice(extra);
        v.into_iter().map(str::to_owned).collect::<Vec<_>>()
    };
    // An unknown variant is refused before anything is trained.
    let bad = strider(&refs(&args(&["--only", "no-such-variant"])));
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no such variant"));
    assert!(!ab.join("runs").exists());
    // One iteration of the first run, then the same command finishes it and the rest.
    let first = strider(&refs(&args(&["--stop-after-iterations", "1"])));
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{err}");
    assert!(err.contains("run the same command again"), "{err}");
    assert!(!ab.join("ablations.json").exists());
    let table = ok(&strider(&refs(&args(&[]))));
    assert!(table.contains("sns_iqm"), "{table}");
    assert!(table.contains("Zero-shot on `unseen`"), "{table}");
    let v = json(&ab.join("ablations.json"));
    let variants = v["variants"].as_array().expect("variants");
    let config =
        std::fs::read_to_string(common::root().join("configs/ablations.toml")).expect("config");
    assert_eq!(
        variants.len(),
        config.matches("[[variants]]").count(),
        "{v}"
    );
    for row in variants {
        let sns = &row["sns"];
        for key in ["sns_iqm", "sns_worst", "sns_coverage_80"] {
            assert!(
                sns[key].as_f64().is_some_and(f64::is_finite),
                "{key}: {row}"
            );
        }
        let m = sns["sns_mean"]["mean"].as_f64().expect("sns_mean");
        assert!(m > 0.0 && m <= 1.2, "{row}");
        assert_eq!(sns["per_task"].as_array().expect("per task").len(), 20);
        assert!(
            sns["per_ground"]["ice"]["sns_mean"]["mean"].is_f64(),
            "{row}"
        );
        // Zero-shot on the unseen split, against its own specialists.
        let u = &row["unseen"];
        assert_eq!(
            u["sns"]["per_task"].as_array().expect("unseen").len(),
            20,
            "{row}"
        );
        assert!(
            u["ratio_to_train"].as_f64().is_some_and(f64::is_finite),
            "{row}"
        );
        assert_eq!(
            u["vs_baseline"].is_null(),
            row["variant"] == "paper-5m",
            "{row}"
        );
        if row["variant"] == "paper-5m" {
            assert!(row["vs_baseline"].is_null());
        } else {
            let d = &row["vs_baseline"];
            let (lo, hi) = (
                d["ci95"][0].as_f64().unwrap(),
                d["ci95"][1].as_f64().unwrap(),
            );
            let mean = d["mean_diff"].as_f64().expect("mean_diff");
            assert!(lo <= mean && mean <= hi, "{d}");
        }
        // A variant that extends another carries both sets of keys.
        if row["variant"] == "distill-three-grounds-20m" {
            assert_eq!(row["set"]["tasks"].as_array().map(Vec::len), Some(60));
            assert!(row["set"]["distill"]["teachers"].is_string(), "{row}");
        }
        // A variant's `compare` list gives one more paired difference each.
        if row["variant"] == "distill-head64-5m" {
            let vs = row["vs"].as_array().expect("vs");
            let names: Vec<&str> = vs.iter().filter_map(|d| d["variant"].as_str()).collect();
            assert_eq!(names, ["head64-5m", "big-batch-kl", "recipe-20m"], "{row}");
        }
    }
    assert!(
        table.contains("`distill-head64-5m` − `head64-5m`"),
        "{table}"
    );
    let _ = std::fs::remove_dir_all(ab);
}

/// Morphology, quick: one policy over the three skeletons and one per skeleton, evaluated
/// per skeleton on both splits; scored wherever the skeleton's specialists are committed.
#[test]
fn morphology_quick_compares_the_mixed_policy_with_one_per_skeleton() {
    let out = dir("morphology");
    let outs = out.to_str().expect("utf8");
    let args = |extra: &[&str]| {
        let mut v = vec![
            "experiment",
            "morphology",
            "--config",
            "configs/morphology.toml",
            "--out",
            outs,
            "--quick",
            "--quiet",
        ];
        v.extend_from_slice(extra);
        v.into_iter().map(str::to_owned).collect::<Vec<_>>()
    };
    let bad = strider(&refs(&args(&["--only", "octopus"])));
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--only octopus"));
    let first = strider(&refs(&args(&["--stop-after-iterations", "1"])));
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{err}");
    assert!(err.contains("run the same command again"), "{err}");
    ok(&strider(&refs(&args(&[]))));
    let v = json(&out.join("table.json"));
    let rows = v["skeletons"].as_array().expect("skeletons");
    let names: Vec<&str> = rows.iter().filter_map(|r| r["skeleton"].as_str()).collect();
    assert_eq!(names, ["hopper", "walker2d", "half-cheetah"]);
    for row in rows {
        for entry in [
            &row["mixed"],
            &row["separate"],
            &row["unseen"],
            &row["unseen"]["separate"],
        ] {
            assert!(
                entry["mean_return"]["mean"]
                    .as_f64()
                    .is_some_and(f64::is_finite),
                "{row}"
            );
        }
        let specialists = common::root().join(format!(
            "docs/results/specialists/{}/specialists.json",
            if row["skeleton"] == "hopper" {
                "train".to_string()
            } else {
                format!("{}-train", row["skeleton"].as_str().unwrap())
            }
        ));
        if specialists.exists() {
            let m = row["mixed"]["sns_mean"]["mean"].as_f64().expect("scored");
            assert!(m.is_finite() && m <= 1.2, "{row}");
            assert_eq!(
                row["mixed"]["per_task"].as_array().expect("tasks").len(),
                20
            );
            let d = &row["mixed_minus_separate"];
            let (lo, hi) = (
                d["ci95"][0].as_f64().unwrap(),
                d["ci95"][1].as_f64().unwrap(),
            );
            let mean = d["mean_diff"].as_f64().expect("mean_diff");
            assert!(lo <= mean && mean <= hi, "{d}");
        }
    }
    // The mixed run's blob drives all three skeletons with one set of weights.
    let blob = std::fs::read(out.join("runs/mixed-s1/policy.blob")).expect("blob");
    let policy = strider_runtime::blob::Policy::from_bytes(&blob).expect("valid");
    assert_eq!(policy.manifest.graph_count(), 3);
    assert!(std::fs::read_to_string(out.join("table.md"))
        .expect("md")
        .contains("| hopper | mixed | train |"));

    // The sequential update's experiment reuses those separate runs and trains its mixed one.
    let sequential = dir("morphology-sequential");
    let sequential_args = [
        "experiment",
        "morphology",
        "--config",
        "configs/morphology-sequential.toml",
        "--out",
        sequential.to_str().expect("utf8"),
        "--runs-from",
        outs,
        "--quick",
        "--quiet",
    ];
    ok(&strider(&sequential_args));
    for name in ["hopper-s1", "walker2d-s1", "half-cheetah-s1"] {
        assert!(
            !sequential.join("runs").join(name).exists(),
            "{name} trained again"
        );
    }
    let mixed = sequential.join("runs/mixed-s1/config.toml");
    let run = std::fs::read_to_string(mixed).expect("config");
    assert!(run.contains("skeleton_update = \"sequential\""), "{run}");
    let v = json(&sequential.join("table.json"));
    assert_eq!(v["skeletons"].as_array().expect("skeletons").len(), 3);
    let _ = std::fs::remove_dir_all(sequential);
    let _ = std::fs::remove_dir_all(out);
}

/// Terrain: a shipped course and one built from pool grounds, the switched embedding
/// against every fixed one and a ground-blind baseline; bad courses refused.
#[test]
fn terrain_scores_switching_against_the_best_fixed_embedding_and_the_baseline() {
    let out = dir("terrain");
    let runs = common::root().join("docs/results/multitask/runs");
    let gnn = runs.join("gnn-embedding-s1/policy.blob");
    let mlp = runs.join("mlp-s1/policy.blob");
    let args = |course: &str| {
        vec![
            "experiment".to_string(),
            "terrain".into(),
            "--policy".into(),
            gnn.display().to_string(),
            "--ppo".into(),
            mlp.display().to_string(),
            "--course".into(),
            course.into(),
            "--episodes".into(),
            "1".into(),
            "--out".into(),
            out.display().to_string(),
        ]
    };
    for bad in ["ice", "ice-lava", "snow"] {
        let o = strider(&refs(&args(bad)));
        assert!(!o.status.success(), "{bad}");
    }
    ok(&strider(&refs(&args("ice-grass-concrete,snow-grass"))));
    let v = json(&out.join("terrain.json"));
    let rows = v["courses"].as_array().expect("courses");
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert_eq!(r["seed"], 1, "the blob's note names its seed");
        let fixed = r["fixed"].as_object().expect("fixed");
        assert_eq!(fixed.len(), 4, "every pool ground without segments: {r}");
        let best = fixed
            .values()
            .filter_map(|x| x.as_f64())
            .fold(f64::MIN, f64::max);
        assert_eq!(r["best_fixed"].as_f64(), Some(best), "{r}");
        assert!(r["switched"].as_f64().is_some_and(f64::is_finite), "{r}");
        assert!(r["ppo"].as_f64().is_some_and(f64::is_finite), "{r}");
        assert!(r["estimated"].is_null(), "no estimator in the blob: {r}");
    }
    // Several robots: each runs every course, its rows named; a robot's rows are those it
    // gets alone.
    let alone = rows[0].clone();
    let mut two = args("ice-grass-concrete");
    let at = two.len() - 1;
    two[at] = out.join("two").display().to_string();
    two.extend(["--robot".into(), "hopper-00,hopper-03".into()]);
    ok(&strider(&refs(&two)));
    let v = json(&out.join("two/terrain.json"));
    let names: Vec<&str> = v["courses"]
        .as_array()
        .expect("courses")
        .iter()
        .filter_map(|r| r["robot"].as_str())
        .collect();
    assert_eq!(names, ["hopper-00", "hopper-03"]);
    assert_eq!(v["courses"][0]["switched"], alone["switched"]);
    assert_eq!(v["courses"][0]["fixed"], alone["fixed"]);
    assert_eq!(alone["robot"], "hopper-00", "the default robot");
    // A blob with a ground estimator adds the controller's own pick; the policy's switched
    // and fixed returns are those of the blob without it.
    let root = common::root();
    let plain = root.join("docs/results/ablations/runs/courses-5m-s1/policy.blob");
    let estimating = root.join("docs/results/terrain/estimators/courses-5m-s1.blob");
    let run = |blob: &std::path::Path, out: &std::path::Path| {
        terrain_on_hopper_03(blob, 2, out);
        json(&out.join("terrain.json"))["courses"][0].clone()
    };
    let (a, b) = (run(&plain, &out), run(&estimating, &out.join("estimating")));
    assert_eq!(a["switched"], b["switched"]);
    assert_eq!(a["fixed"], b["fixed"]);
    let e = &b["estimated"];
    assert!(e["return"].as_f64().is_some_and(f64::is_finite), "{b}");
    assert!(
        e["accuracy"]
            .as_f64()
            .is_some_and(|x| (0.0..=1.0).contains(&x)),
        "{b}"
    );
    assert!(e["estimator_macs"].as_u64().is_some_and(|m| m > 0), "{b}");
    // Easing the ground row in at each boundary changes the switched run only.
    let eased = out.join("eased");
    terrain_on_hopper_03_with(&plain, 2, &eased, &["--ground-blend-cycles", "10"]);
    let v = json(&eased.join("terrain.json"));
    assert_eq!(v["ground_blend_cycles"], 10);
    let c = &v["courses"][0];
    assert_eq!(c["fixed"], a["fixed"]);
    assert_ne!(c["switched"], a["switched"]);
    let _ = std::fs::remove_dir_all(out);
}

/// `experiment terrain` of `blob` on hopper-03 over ice → grass → concrete into `out`.
fn terrain_on_hopper_03(blob: &Path, episodes: u32, out: &Path) {
    terrain_on_hopper_03_with(blob, episodes, out, &[]);
}

/// [`terrain_on_hopper_03`] with `extra` flags.
fn terrain_on_hopper_03_with(blob: &Path, episodes: u32, out: &Path, extra: &[&str]) {
    let episodes = episodes.to_string();
    let mut args = vec![
        "experiment",
        "terrain",
        "--policy",
        blob.to_str().expect("utf8"),
        "--robot",
        "hopper-03",
        "--course",
        "ice-grass-concrete",
        "--episodes",
        &episodes,
        "--out",
        out.to_str().expect("utf8"),
    ];
    args.extend_from_slice(extra);
    ok(&strider(&args));
}

/// `experiment terrain-paired`: a real terrain output against a copy whose switched return
/// is 100 higher differs by exactly that; the estimator's condition pairs with the switched
/// one of the same runs; unmatched rows and a missing condition are refused.
#[test]
fn terrain_paired_differences_rows_and_refuses_unmatched_ones() {
    let out = dir("terrain-paired");
    let blob = common::root().join("docs/results/terrain/estimators/courses-5m-s1.blob");
    let (a, b, c) = (out.join("a"), out.join("b"), out.join("c"));
    terrain_on_hopper_03(&blob, 1, &a);
    let v = json(&a.join("terrain.json"));
    let mut shifted = v.clone();
    let row = &mut shifted["courses"][0];
    let x = row["switched"].as_f64().expect("a number");
    row["switched"] = serde_json::json!(x + 100.0);
    row["estimated"] = serde_json::Value::Null;
    let mut other_seed = v.clone();
    other_seed["courses"][0]["seed"] = serde_json::json!(2);
    for (d, w) in [(&b, shifted), (&c, other_seed)] {
        std::fs::create_dir_all(d).expect("dir");
        std::fs::write(d.join("terrain.json"), w.to_string()).expect("write");
    }
    let paired = |this: &std::path::Path, rest: &[&str]| {
        let mut args = vec![
            "experiment",
            "terrain-paired",
            "--this",
            this.to_str().expect("utf8"),
            "--json",
        ];
        args.extend_from_slice(rest);
        strider(&args)
    };
    let p: serde_json::Value =
        serde_json::from_str(&ok(&paired(&a, &["--that", b.to_str().expect("utf8")])))
            .expect("json");
    assert_eq!(p["rows"], 1);
    for k in ["minus_best_fixed_diff", "return_diff"] {
        let m = p[k]["mean"].as_f64().expect("mean");
        assert!((m + 100.0).abs() < 1e-9, "{k}: {p}");
    }
    let gap = |side: &str| p[side]["mean_minus_best_fixed"].as_f64().expect("gap");
    assert!((gap("that") - gap("this") - 100.0).abs() < 1e-9, "{p}");
    // The estimator against the switched embedding, both of `a`.
    let e: serde_json::Value =
        serde_json::from_str(&ok(&paired(&a, &["--this-condition", "estimated"]))).expect("json");
    let r = &v["courses"][0];
    let expected = r["estimated"]["return"].as_f64().expect("estimated") - x;
    let got = e["return_diff"]["mean"].as_f64().expect("diff");
    assert!((got - expected).abs() < 1e-9, "{e}");
    assert_eq!(e["this"]["condition"], "estimated");
    let o = paired(&a, &["--that", c.to_str().expect("utf8")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("different (robot, course, seed) rows"));
    let o = paired(&b, &["--this-condition", "estimated"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no estimated return"));
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn robustness_runs_every_link_condition_and_never_emits_a_bad_command() {
    let out = dir("robustness");
    let gnn = common::root().join("docs/results/multitask/runs/gnn-embedding-s1/policy.blob");
    let mlp = common::root().join("docs/results/multitask/runs/mlp-s1/policy.blob");
    let table = ok(&strider(&[
        "experiment",
        "robustness",
        // Several blobs after one flag (as a shell's brace expansion writes them).
        "--policy",
        gnn.to_str().expect("utf8"),
        mlp.to_str().expect("utf8"),
        "--tasks",
        "hopper-03:concrete",
        "--episodes",
        "1",
        "--out",
        out.to_str().expect("utf8"),
    ]));
    assert!(table.contains("fraction of clean"), "{table}");
    let v = json(&out.join("robustness.json"));
    let rows = v["conditions"].as_array().expect("conditions");
    assert_eq!(rows.len(), 2 * 14);
    for method in ["gnn-embedding", "mlp"] {
        let mine: Vec<&Value> = rows.iter().filter(|r| r["method"] == method).collect();
        assert_eq!(mine.len(), 14);
        assert_eq!(mine[0]["drop_pct"], 0.0);
        assert_eq!(mine[0]["fraction_of_clean"], 1.0);
        assert!(mine.iter().any(|r| r["delay_ms"].as_f64() > Some(0.0)));
    }
    for r in rows {
        for key in [
            "method",
            "drop_pct",
            "corrupt_pct",
            "delay_ms",
            "jitter_ms",
            "mean_return",
            "fraction_of_clean",
        ] {
            assert!(!r[key].is_null(), "{key}: {r}");
        }
        assert_eq!(r["bad_commands"], 0, "{r}");
        assert!(r["commands"].as_u64() > Some(0), "{r}");
    }
    assert!(out.join("robustness.png").exists());
    let _ = std::fs::remove_dir_all(out);
}

/// The recipe protocols' GNN-embedding rows are committed ablation runs (`distill-gated-20m`,
/// `distill-gated-head128-20m` with its snapshots for the 128-wide protocol, and
/// `three-grounds-20m` for the three-grounds transfer): their configurations match, so
/// `--runs-from` finds them and only the baselines train.
#[test]
fn the_recipe_protocols_reuse_the_committed_distilled_runs() {
    for (experiment, config, variant) in [
        ("multitask", "recipe-multitask", "distill-gated-20m"),
        (
            "multitask",
            "recipe-multitask-128",
            "distill-gated-head128-20m",
        ),
        ("transfer", "three-grounds-transfer", "three-grounds-20m"),
        (
            "transfer",
            "three-grounds-transfer-critic",
            "three-grounds-critic-20m",
        ),
    ] {
        let d = dir(config);
        let path = format!("configs/{config}.toml");
        let out = strider(&[
            "experiment",
            experiment,
            "--config",
            &path,
            "--out",
            d.to_str().expect("utf8"),
            "--runs-from",
            "docs/results/ablations",
            "--stop-after-iterations",
            "1",
            "--quiet",
        ]);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        for seed in 1..=3 {
            assert!(
                err.contains(&format!(
                    "gnn-embedding-s{seed}: docs/results/ablations/runs/{variant}-s{seed}\n"
                )),
                "{config}: {err}"
            );
        }
        assert!(!d.join("runs/gnn-embedding-s1").exists(), "{err}");
        assert!(
            err.contains("mlp-embedding-s1 stopped before its last iteration"),
            "{config}: {err}"
        );
        let _ = std::fs::remove_dir_all(d);
    }
}
