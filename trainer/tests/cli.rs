//! The `strider` command line, run as a user would.

mod common;

use common::{root, stderr, stdout, strider, temp_dir};
use std::path::PathBuf;
use std::process::Command;

#[test]
fn import_mjcf_json_gives_mujoco_masses() {
    let o = strider(&["sim", "import-mjcf", "sim/data/mjcf/hopper.xml", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    // MuJoCo 4.0.1's compiled masses (sim/tests/data/hopper_params.txt).
    let want = [3.665191429, 4.057890511, 2.781356696, 5.31557477];
    let bodies = v["bodies"].as_array().expect("bodies");
    assert_eq!(bodies.len(), 4);
    for (b, w) in bodies.iter().zip(want) {
        let m = b["mass"].as_f64().expect("mass");
        assert!((m - w).abs() / w < 0.01, "{m} vs {w}");
    }
    assert!((v["total_mass"].as_f64().expect("total") - 15.82001341).abs() < 1e-3);
    assert_eq!(v["skeleton"], "hopper");
    for (f, skeleton) in [
        ("walker2d_v5.xml", "walker2d"),
        ("half_cheetah.xml", "half-cheetah"),
    ] {
        let o = strider(&[
            "sim",
            "import-mjcf",
            &format!("sim/data/mjcf/{f}"),
            "--json",
        ]);
        assert!(o.status.success(), "{f}: {}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
        assert_eq!(v["skeleton"], skeleton, "{f}");
    }
}

#[test]
fn rollout_writes_the_reference_csv_layout() {
    let out = std::env::temp_dir().join(format!("strider-cli-rollout-{}.csv", std::process::id()));
    let o = strider(&[
        "sim",
        "rollout",
        "--actions",
        "sine",
        "--csv",
        out.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).expect("csv written");
    let reference =
        std::fs::read_to_string(root().join("sim/tests/data/hopper_ref_traj.csv")).expect("ref");
    assert_eq!(
        text.lines().next(),
        reference.lines().next(),
        "same columns"
    );
    assert_eq!(text.lines().count(), 302, "header + reset row + 300 steps");
    assert!(
        stderr(&o).contains("first termination step Some(41)"),
        "{}",
        stderr(&o)
    );
    let o = strider(&[
        "sim",
        "rollout",
        "--actions",
        "zero",
        "--csv",
        out.to_str().expect("utf8"),
        "--task",
        "hopper-03:snow",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let _ = std::fs::remove_file(out);
}

/// The Gymnasium rules per skeleton, from the command line: Walker2d-v5's sine rollout falls
/// within two steps of MuJoCo's step 25, HalfCheetah-v5's never terminates.
#[test]
fn rollout_reports_each_skeletons_termination() {
    let report = |model: &str| -> serde_json::Value {
        let mjcf = root().join("sim/data/mjcf").join(model);
        let o = strider(&[
            "sim",
            "rollout",
            "--actions",
            "sine",
            "--mjcf",
            mjcf.to_str().expect("utf8"),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_str(&stdout(&o)).expect("json")
    };
    let walker = report("walker2d_v5.xml");
    assert_eq!(walker["skeleton"], "walker2d");
    let step = walker["first_termination_step"]
        .as_i64()
        .expect("terminates");
    assert!((step - 25).abs() <= 2, "{walker}");
    let cheetah = report("half_cheetah.xml");
    assert_eq!(cheetah["skeleton"], "half-cheetah");
    assert_eq!(cheetah["steps"], 300);
    assert!(cheetah["first_termination_step"].is_null(), "{cheetah}");
}

#[test]
fn tasks_json_lists_the_splits() {
    let o = strider(&["sim", "tasks", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v["robots"].as_array().expect("robots").len(), 20);
    assert_eq!(v["train"].as_array().expect("train").len(), 20);
    assert_eq!(v["unseen"].as_array().expect("unseen").len(), 20);
}

/// `strider … | head`: output into a closed pipe ends the process by SIGPIPE, as `cat`'s
/// would, without a panic message.
#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let o = Command::new(common::exe())
        .args(["sim", "tasks", "--json"])
        .current_dir(common::root())
        .stdout(writer)
        .output()
        .expect("runs");
    assert_eq!(o.status.signal(), Some(13), "{}", stderr(&o));
    assert!(o.stderr.is_empty(), "{}", stderr(&o));
}

#[test]
fn bad_input_exits_non_zero_with_a_clear_message() {
    let o = strider(&["sim", "import-mjcf", "/nonexistent/robot.xml"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("/nonexistent/robot.xml") && stderr(&o).contains("cannot read"),
        "{}",
        stderr(&o)
    );
    let o = strider(&[
        "sim",
        "rollout",
        "--csv",
        "/tmp/x.csv",
        "--task",
        "hopper-00:lava",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("unknown ground `lava`"),
        "{}",
        stderr(&o)
    );
    let o = strider(&["sim", "rollout", "--actions", "jump", "--csv", "/tmp/x.csv"]);
    assert_eq!(o.status.code(), Some(2), "usage error");
    let bad = std::env::temp_dir().join(format!("strider-cli-bad-{}.xml", std::process::id()));
    std::fs::write(&bad, "<mujoco><worldbody><body name=\"a\"><geom type=\"box\" size=\"1 1 1\"/></body></worldbody></mujoco>").expect("write");
    let o = strider(&["sim", "import-mjcf", bad.to_str().expect("utf8")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("unsupported MJCF features") && stderr(&o).contains("box"),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_file(bad);
    let o = strider(&["select", "--run", "/nonexistent/run"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("/nonexistent/run") && stderr(&o).contains("no config.toml"),
        "{}",
        stderr(&o)
    );
}

/// The demo end to end on a tiny budget (its skill is measured by hand: README and notes).
#[test]
fn demo_trains_exports_runs_hil_evaluates_and_renders() {
    let out = run_dir("demo");
    let o = strider(&[
        "demo",
        "--out",
        out.to_str().expect("utf8"),
        "--steps",
        "4096",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    for want in [
        "1. training",
        "2. exported",
        "3. hardware in the loop",
        "hopper-00:concrete   seen",
        "hopper-00:grass      unseen",
        "4. evaluation",
        "hopper-03:concrete",
        "5. wrote",
    ] {
        assert!(s.contains(want), "`{want}` missing:\n{s}");
    }
    for f in ["policy.blob", "rollout.gif", "curves.png", "metrics.csv"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let gif = std::fs::read(out.join("rollout.gif")).expect("gif");
    assert_eq!(&gif[..6], b"GIF89a");
    // Again: the finished run is reused, not retrained.
    let o = strider(&[
        "demo",
        "--out",
        out.to_str().expect("utf8"),
        "--steps",
        "4096",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming"), "{}", stderr(&o));
    // Another budget in the same directory is refused.
    let o = strider(&[
        "demo",
        "--out",
        out.to_str().expect("utf8"),
        "--steps",
        "8192",
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn render_draws_gif_and_svg_and_refuses_other_formats() {
    let out = run_dir("render");
    let o = strider(&[
        "train",
        "--method",
        "mlp",
        "--tasks",
        "hopper-00:ice",
        "--steps",
        "2048",
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let blob = out.join("policy.blob");
    for ext in ["gif", "svg"] {
        let f = out.join(format!("run.{ext}"));
        let o = strider(&[
            "render",
            "--policy",
            blob.to_str().expect("utf8"),
            "--task",
            "hopper-00:ice",
            "--out",
            f.to_str().expect("utf8"),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let bytes = std::fs::read(&f).expect("written");
        if ext == "gif" {
            assert_eq!(&bytes[..6], b"GIF89a");
        } else {
            let text = String::from_utf8(bytes).expect("svg text");
            assert!(
                text.contains("<svg") && text.contains("hopper-00:ice"),
                "{text}"
            );
        }
    }
    let o = strider(&[
        "render",
        "--policy",
        blob.to_str().expect("utf8"),
        "--task",
        "hopper-00:ice",
        "--out",
        out.join("run.mp4").to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains(".gif or .svg"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn bench_sim_json_has_the_documented_keys() {
    let o = strider(&[
        "bench",
        "sim",
        "--json",
        "--steps",
        "800",
        "--repeats",
        "1",
        "--no-mujoco",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for k in [
        "env_steps_per_s_1thread",
        "env_steps_per_s_all",
        "scaling_all_vs_1thread",
    ] {
        assert!(v[k].as_f64().is_some_and(|x| x > 0.0), "{k}: {}", v[k]);
    }
    // No comparator measured in this run: no ratio.
    assert!(v["ratio_1thread_vs_mujoco"].is_null(), "{}", v);
    assert!(v["mujoco_env_steps_per_s_1thread"].is_null(), "{}", v);
    let skeletons: Vec<_> = v["skeletons"]
        .as_array()
        .expect("skeletons")
        .iter()
        .map(|s| {
            let speed = s["env_steps_per_s_1thread"].as_f64().unwrap_or(0.0);
            assert!(speed > 0.0 && s["ratio_1thread_vs_mujoco"].is_null(), "{s}");
            s["skeleton"].as_str().expect("name").to_owned()
        })
        .collect();
    assert_eq!(skeletons, ["walker2d", "half-cheetah"]);
}

/// `sample-robots` regenerates each shipped family from its recorded command: the Hopper's
/// with HCP's ranges, the Walker2d's and HalfCheetah's within ±25 % of their base.
#[test]
fn sample_robots_regenerates_the_shipped_families() {
    let dir = std::env::temp_dir().join(format!("strider-cli-family-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("mjcf")).expect("dir");
    for (family, model) in [
        ("hopper", "hopper.xml"),
        ("walker2d", "walker2d_v5.xml"),
        ("half-cheetah", "half_cheetah.xml"),
    ] {
        std::fs::copy(
            root().join("sim/data/mjcf").join(model),
            dir.join("mjcf").join(model),
        )
        .expect("copy");
        let out = dir.join(format!("{family}-family.toml"));
        let o = strider(&[
            "sim",
            "sample-robots",
            "--base-mjcf",
            &format!("mjcf/{model}"),
            "--count",
            "20",
            "--seed",
            "2026",
            "--prefix",
            family,
            "--out",
            out.to_str().expect("utf8"),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let body = |t: String| {
            t.lines()
                .filter(|l| !l.starts_with('#'))
                .collect::<Vec<_>>()
                .join("\n")
        };
        let ours = body(std::fs::read_to_string(&out).expect("written"));
        let shipped = root().join(format!("sim/data/{family}-family.toml"));
        let shipped = body(std::fs::read_to_string(shipped).expect("shipped"));
        assert_eq!(ours, shipped, "{family}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn inspect_reports_valid_blobs_and_rejects_corrupt_ones() {
    let o = strider(&[
        "inspect",
        "runtime/tests/data/golden-gnn-paper.blob",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v["valid"], true);
    assert_eq!(v["model"], "GnnEmbedding");
    assert_eq!(v["hidden"], 64);
    assert_eq!(v["macs_per_step"], 99008);
    assert!(v["ram_bytes_controller"].as_u64().expect("ram") > 0);
    let mut bytes =
        std::fs::read(root().join("runtime/tests/data/golden-gnn-paper.blob")).expect("blob");
    bytes[7000] ^= 1;
    let bad = std::env::temp_dir().join(format!("strider-cli-corrupt-{}.blob", std::process::id()));
    std::fs::write(&bad, &bytes).expect("write");
    let o = strider(&["inspect", bad.to_str().expect("utf8"), "--json"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("CRC mismatch"), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v["valid"], false);
    std::fs::write(&bad, &bytes[..100]).expect("write");
    let o = strider(&["inspect", bad.to_str().expect("utf8")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cut short"), "{}", stderr(&o));
    let _ = std::fs::remove_file(bad);
    let o = strider(&["inspect", "/nonexistent.blob"]);
    assert_eq!(o.status.code(), Some(1));
}

#[test]
fn bench_runtime_json_has_the_documented_keys() {
    let o = strider(&["bench", "runtime", "--json", "--steps", "300"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for cfg in ["paper", "compact"] {
        for k in ["p50_ns", "p99_ns", "max_ns", "macs"] {
            assert!(
                v[cfg][k].as_u64().is_some_and(|x| x > 0),
                "{cfg}.{k}: {}",
                v[cfg][k]
            );
        }
    }
    assert!(v["paper"]["macs"].as_u64() > v["compact"]["macs"].as_u64());
}

fn run_dir(name: &str) -> PathBuf {
    temp_dir(&format!("cli-{name}"))
}

fn returns(metrics: &std::path::Path) -> Vec<f64> {
    let text = std::fs::read_to_string(metrics).expect("metrics.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "mean_return")
        .expect("mean_return column");
    lines
        .map(|l| {
            l.split(',')
                .nth(col)
                .expect("value")
                .parse::<f64>()
                .unwrap_or(f64::NAN)
        })
        .collect()
}

/// A short PPO run on the reference Hopper must show the return rising; its blob must
/// export, inspect and evaluate through the runtime.
#[test]
fn smoke_training_raises_the_return_and_exports_a_runnable_blob() {
    let out = run_dir("train-mlp");
    let o = strider(&[
        "train",
        "--config",
        "configs/hopper-mlp.toml",
        "--method",
        "mlp",
        "--tasks",
        "hopper-00:concrete",
        "--steps",
        "32768",
        "--seed",
        "3",
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: Vec<f64> = returns(&out.join("metrics.csv"))
        .into_iter()
        .filter(|v| v.is_finite())
        .collect();
    assert!(r.len() >= 10, "{r:?}");
    let early = r[..3].iter().sum::<f64>() / 3.0;
    let late = r[r.len() - 3..].iter().sum::<f64>() / 3.0;
    assert!(
        late > early + 50.0,
        "return did not rise: early {early:.1}, late {late:.1} ({r:?})"
    );
    for f in [
        "config.toml",
        "metrics.csv",
        "checkpoint.json",
        "policy.blob",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let blob = out.join("exported.blob");
    let o = strider(&[
        "export",
        "--checkpoint",
        out.to_str().expect("utf8"),
        "--out",
        blob.to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        std::fs::read(&blob).expect("exported")
            == std::fs::read(out.join("policy.blob")).expect("policy"),
        "export reproduces the run's blob"
    );
    let o = strider(&["inspect", blob.to_str().expect("utf8"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = strider(&[
        "eval",
        "--policy",
        blob.to_str().expect("utf8"),
        "--tasks",
        "hopper-00:concrete",
        "--episodes",
        "3",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v[0]["task"], "hopper-00:concrete");
    assert!(v[0]["mean_return"].as_f64().expect("return") > 0.0);
    assert!(v[0]["mean_length"].as_f64().expect("length") >= 1.0);
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn gnn_embedding_trains_on_the_split_and_evaluates_unseen_tasks() {
    let out = run_dir("train-gnn");
    let o = strider(&[
        "train",
        "--method",
        "gnn-embedding",
        "--steps",
        "4096",
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The default batch shape is the recipe's, 40 worlds × 128 steps.
    assert!(
        stderr(&o).contains("4096 env steps rounded up to 1 whole iterations of 5120"),
        "{}",
        stderr(&o)
    );
    let o = strider(&[
        "eval",
        "--policy",
        out.join("policy.blob").to_str().expect("utf8"),
        "--tasks",
        "unseen",
        "--episodes",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    assert_eq!(v.as_array().expect("rows").len(), 20);
    let o = strider(&[
        "train",
        "--method",
        "mlp",
        "--steps",
        "100",
        "--out",
        out.to_str().expect("utf8"),
        "--resume",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "resume with a configuration is a usage error, not faked"
    );
    let _ = std::fs::remove_dir_all(out);
}

/// `strider train` without a config keeps the recipe's snapshots and, once the run has
/// finished (not when it stops early), writes the best of them to `selected.blob`; a run
/// replaced with `--overwrite` selects among its own snapshots only.
#[test]
fn train_without_a_config_keeps_snapshots_and_selects_the_best() {
    let out = run_dir("train-select");
    let train = |steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--tasks",
            "hopper-00:concrete",
            "--steps",
            steps,
            "--out",
            out.to_str().expect("utf8"),
        ];
        args.extend_from_slice(extra);
        strider(&args)
    };
    let selection = || -> serde_json::Value {
        let text = std::fs::read_to_string(out.join("selection.json")).expect("selection");
        serde_json::from_str(&text).expect("json")
    };
    // 8 iterations of 40 × 128: snapshots at 7 and 8 (the last quarter, and the last).
    let o = train("40960", &["--stop-after-iterations", "4", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        !out.join("selected.blob").exists(),
        "stopped early: nothing selected"
    );
    let cfg = std::fs::read_to_string(out.join("config.toml")).expect("config");
    assert!(
        cfg.contains("snapshots = 8") && cfg.contains("head = [128, 128]"),
        "{cfg}"
    );
    let o = strider(&["train", "--resume", "--out", out.to_str().expect("utf8")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("<- selected"), "{}", stdout(&o));
    let s = selection();
    let iterations: Vec<u64> = s["candidates"]
        .as_array()
        .expect("candidates")
        .iter()
        .map(|c| c["iteration"].as_u64().expect("iteration"))
        .collect();
    assert_eq!(iterations, [7, 8]);
    let chosen = s["selected"].as_u64().expect("selected");
    assert_eq!(
        std::fs::read(out.join("selected.blob")).expect("selected.blob"),
        std::fs::read(out.join(format!("snapshots/iter-{chosen:06}.blob"))).expect("snapshot"),
    );
    let o = train("5120", &["--overwrite", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        selection()["candidates"]
            .as_array()
            .expect("candidates")
            .len(),
        1
    );
    assert_eq!(selection()["selected"], 1);
    let _ = std::fs::remove_dir_all(out);
}

/// Metrics rows without the wall-clock columns.
fn stable_rows(metrics: &std::path::Path) -> Vec<String> {
    let text = std::fs::read_to_string(metrics).expect("metrics.csv");
    let header: Vec<&str> = text.lines().next().expect("header").split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !matches!(header[i], "wall_s" | "rollout_s" | "update_s"))
        .collect();
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

#[test]
fn stop_and_resume_continue_bit_for_bit() {
    let straight = run_dir("resume-a");
    let split = run_dir("resume-b");
    let common = [
        "train",
        "--config",
        "configs/hopper-mlp.toml",
        "--method",
        "mlp",
        "--tasks",
        "hopper-00:concrete,hopper-03:snow",
        "--steps",
        "24576",
        "--seed",
        "9",
        "--quiet",
    ];
    let mut args = common.to_vec();
    args.extend(["--out", straight.to_str().expect("utf8")]);
    let o = strider(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut args = common.to_vec();
    args.extend([
        "--out",
        split.to_str().expect("utf8"),
        "--stop-after-iterations",
        "5",
    ]);
    let o = strider(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("now at iteration 5/12"),
        "{}",
        stderr(&o)
    );
    let o = strider(&[
        "train",
        "--resume",
        "--out",
        split.to_str().expect("utf8"),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming") && stderr(&o).contains("at iteration 5"),
        "{}",
        stderr(&o)
    );
    let a: serde_json::Value =
        serde_json::from_slice(&std::fs::read(straight.join("checkpoint.json")).expect("a"))
            .expect("json");
    let b: serde_json::Value =
        serde_json::from_slice(&std::fs::read(split.join("checkpoint.json")).expect("b"))
            .expect("json");
    assert_eq!(a["learner"]["iteration"], 12);
    assert!(
        a["learner"] == b["learner"],
        "learner state differs after resume"
    );
    assert!(
        a["worlds"] == b["worlds"],
        "world state differs after resume"
    );
    assert_eq!(
        stable_rows(&straight.join("metrics.csv")),
        stable_rows(&split.join("metrics.csv"))
    );
    // `wall_s` counts the training of both invocations: it never falls at the resume.
    let wall: Vec<f64> = std::fs::read_to_string(split.join("metrics.csv"))
        .expect("metrics.csv")
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .nth(2)
                .expect("wall_s")
                .parse()
                .expect("number")
        })
        .collect();
    assert!(wall.windows(2).all(|w| w[1] >= w[0]), "{wall:?}");
    assert!(
        std::fs::read(straight.join("policy.blob")).expect("a")
            == std::fs::read(split.join("policy.blob")).expect("b")
    );
    // Resuming with a conflicting flag is refused (a usage error).
    let o = strider(&[
        "train",
        "--resume",
        "--seed",
        "2",
        "--out",
        split.to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(straight);
    let _ = std::fs::remove_dir_all(split);
}

#[test]
fn bench_train_json_has_the_documented_keys() {
    let o = strider(&[
        "bench",
        "train",
        "--json",
        "--iterations",
        "1",
        "--repeats",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for k in ["mlp", "gnn_paper", "gnn_compact", "recipe"] {
        for f in [
            "env_steps_per_s",
            "env_steps_per_s_1thread",
            "update_gflops",
            "scaling_all_vs_1thread",
        ] {
            assert!(
                v[k][f].as_f64().is_some_and(|x| x > 0.0),
                "{k}.{f}: {}",
                v[k][f]
            );
        }
    }
    assert!(v["sgemm_peak_gflops"].as_f64().is_some_and(|x| x > 0.0));
    if v["threads"].as_u64().is_some_and(|t| t > 1) {
        let l = &v["loaded"];
        assert_eq!(l["config"], "mlp", "{l}");
        for f in [
            "env_steps_per_s",
            "env_steps_per_s_1thread",
            "env_steps_per_s_lockstep",
            "all_vs_1thread",
        ] {
            assert!(l[f].as_f64().is_some_and(|x| x > 0.0), "loaded.{f}: {l}");
        }
    }
}

#[test]
fn ctrl_c_writes_a_checkpoint_that_resumes() {
    let out = run_dir("sigint");
    let child = Command::new(common::exe())
        .args([
            "train",
            "--method",
            "mlp",
            "--tasks",
            "hopper-00:concrete",
            "--steps",
            "2000000",
            "--quiet",
            "--out",
            out.to_str().expect("utf8"),
        ])
        .current_dir(root())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    // Wait for a few iterations, then interrupt as a user's Ctrl-C would.
    let metrics = out.join("metrics.csv");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&metrics)
        .map(|t| t.lines().count())
        .unwrap_or(0)
        < 4
    {
        assert!(t0.elapsed().as_secs() < 120, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(status.success());
    let o = child.wait_with_output().expect("wait");
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("interrupted: checkpoint at iteration"),
        "{}",
        stderr(&o)
    );
    let ck: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint.json")).expect("checkpoint"))
            .expect("json");
    let it = ck["learner"]["iteration"].as_u64().expect("iteration");
    assert!(it >= 3);
    // The interrupted run resumes (stopping again right away).
    let o = strider(&[
        "train",
        "--resume",
        "--out",
        out.to_str().expect("utf8"),
        "--quiet",
        "--stop-after-iterations",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("now at iteration {}/", it + 1)),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_dir_all(out);
}

/// A directory holding a run is not trained over: refused, untouched, until `--overwrite`;
/// budgets are never silently changed (zero refused, rounding said).
#[test]
fn train_refuses_to_overwrite_a_run_and_says_when_it_rounds() {
    let out = run_dir("overwrite");
    let train = |steps: &str, extra: &[&str]| {
        let mut args = vec!["--quiet"];
        args.extend_from_slice(extra);
        train_mlp(&out, steps, &args)
    };
    let o = train("4096", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    // CleanRL's 8 worlds × 256 steps: 4096 is two whole iterations, nothing to say.
    assert!(!stderr(&o).contains("rounded"), "{}", stderr(&o));
    let before = std::fs::read(out.join("checkpoint.json")).expect("checkpoint");
    let o = train("4096", &["--seed", "5"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--resume") && stderr(&o).contains("--overwrite"),
        "{}",
        stderr(&o)
    );
    assert!(std::fs::read(out.join("checkpoint.json")).expect("kept") == before);
    let o = train("3000", &["--seed", "5", "--overwrite"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("3000 env steps rounded up to 2 whole iterations of 2048: 4096"),
        "{}",
        stderr(&o)
    );
    assert!(std::fs::read(out.join("checkpoint.json")).expect("new") != before);
    // More tasks than worlds: one world per task, the samples per iteration kept, said.
    let o = strider(&[
        "train",
        "--config",
        "configs/hopper-mlp.toml",
        "--tasks",
        "train",
        "--steps",
        "2040",
        "--out",
        out.to_str().expect("utf8"),
        "--overwrite",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("20 tasks: using 20 worlds × 102 steps per iteration"),
        "{}",
        stderr(&o)
    );
    let _ = std::fs::remove_dir_all(out);
}

/// Zero budgets and out-of-range values are usage errors (exit 2), said in one line.
#[test]
fn zero_and_out_of_range_values_are_usage_errors() {
    let blob = "docs/results/multitask/runs/gnn-embedding-s1/policy.blob";
    for args in [
        &["train", "--steps", "0", "--out", "/tmp/strider-never"][..],
        &["eval", "--policy", blob, "--episodes", "0"],
        &[
            "hil",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--drop-pct",
            "150",
        ],
        &[
            "hil",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--delay-ms=-1",
        ],
        &[
            "hil",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--episodes",
            "0",
        ],
        &[
            "controller",
            "--listen",
            "127.0.0.1:0",
            "--policy",
            blob,
            "--idle-timeout-s",
            "0",
        ],
        &["bench", "sim", "--repeats", "0"],
        &[
            "render",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--out",
            "x.gif",
            "--steps",
            "0",
        ],
    ] {
        let o = strider(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("error: invalid value"),
            "{args:?}: {}",
            stderr(&o)
        );
    }
    assert!(!std::path::Path::new("/tmp/strider-never").exists());
}

/// Errors are one plain line each: no Rust debug dumps, no reason said twice.
#[test]
fn errors_carry_no_debug_text() {
    let blob = "docs/results/multitask/runs/gnn-embedding-s1/policy.blob";
    for args in [
        &["sim", "import-mjcf", "/nonexistent/robot.xml"][..],
        &["eval", "--policy", "/nonexistent/policy.blob"],
        &[
            "train",
            "--config",
            "/nonexistent/config.toml",
            "--out",
            "/tmp/strider-never",
        ],
        &[
            "render",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--out",
            "/nonexistent/x.gif",
        ],
        &[
            "render",
            "--policy",
            blob,
            "--task",
            "hopper-00:ice",
            "--out",
            "/nonexistent/x.svg",
        ],
        &[
            "adapt",
            "--policy",
            blob,
            "--robot",
            "/nonexistent/robot.toml",
            "--out",
            "/tmp/x.blob",
        ],
    ] {
        let o = strider(args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let err = stderr(&o);
        assert!(
            err.starts_with("error: ") && err.lines().count() == 1,
            "{args:?}: {err}"
        );
        for debug in ["Os {", "kind:", "IOError(", "Error {"] {
            assert!(!err.contains(debug), "{args:?}: {err}");
        }
        assert!(err.matches("No such file").count() <= 1, "{args:?}: {err}");
        assert!(err.contains("/nonexistent/"), "{args:?}: {err}");
    }
}

/// Off a terminal (here: stderr is a pipe) training reports its progress in plain lines.
#[test]
fn training_off_a_terminal_prints_progress_lines() {
    let out = run_dir("progress");
    let o = train_mlp(&out, "4096", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("4096/4096 env steps (100 %)"), "{err}");
    assert!(err.contains("env-steps/s") && err.contains("left"), "{err}");
    // No terminal control codes in a log.
    assert!(!err.contains('\u{1b}'), "{err:?}");
    let _ = std::fs::remove_dir_all(out);
}

/// `strider train` of the MLP on hopper-00:concrete (CleanRL's settings,
/// `configs/hopper-mlp.toml`) for `steps` into `out`, with `extra`.
fn train_mlp(out: &std::path::Path, steps: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "--config",
        "configs/hopper-mlp.toml",
        "--method",
        "mlp",
        "--tasks",
        "hopper-00:concrete",
        "--steps",
        steps,
        "--out",
        out.to_str().expect("utf8"),
    ];
    args.extend_from_slice(extra);
    strider(&args)
}

/// `export --format ihex` of a committed blob: binutils' `objcopy -I ihex -O binary` gives
/// the blob back bit for bit, and the HEX places it at the firmware's address; `bin` is the
/// blob's bytes; a bad address or two inputs are usage errors; a corrupted blob is refused.
#[test]
fn export_writes_intel_hex_and_raw_images_of_a_blob() {
    let out = run_dir("ihex");
    std::fs::create_dir_all(&out).expect("dir");
    let path = |p: &std::path::Path| p.to_str().expect("utf8").to_owned();
    let export = |blob: &std::path::Path, to: &std::path::Path, extra: &[&str]| {
        let (blob, to) = (path(blob), path(to));
        let mut args = vec!["export", "--policy", &blob, "--out", &to];
        args.extend_from_slice(extra);
        strider(&args)
    };
    let blob_path = root().join("runtime/tests/data/golden-gnn-feature-mlp.blob");
    let blob = std::fs::read(&blob_path).expect("blob");
    let hex = out.join("policy.hex");
    let o = export(&blob_path, &hex, &["--format", "ihex"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&hex).expect("hex");
    // Extended linear address 0x0010, then data from offset 0.
    assert!(text.starts_with(":020000040010EA\n"), "{}", &text[..40]);
    let bin = out.join("from-hex.bin");
    let objcopy = Command::new("objcopy")
        .args(["-I", "ihex", "-O", "binary"])
        .arg(&hex)
        .arg(&bin)
        .status();
    match objcopy {
        Ok(s) => {
            assert!(s.success(), "objcopy failed");
            assert!(std::fs::read(&bin).expect("bin") == blob, "not the blob");
        }
        Err(e) => eprintln!("objcopy not run ({e}); HEX checked by the unit tests only"),
    }
    let raw = out.join("policy.bin");
    let o = export(&blob_path, &raw, &["--format", "bin"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::read(&raw).expect("raw") == blob);
    let o = export(
        &blob_path,
        &hex,
        &["--format", "ihex", "--address", "flash"],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("not a 32-bit address"),
        "{}",
        stderr(&o)
    );
    let o = export(&blob_path, &hex, &["--checkpoint", &path(&out)]);
    assert_eq!(o.status.code(), Some(2));
    let bad = out.join("bad.blob");
    let mut b = blob.clone();
    b[40] ^= 1;
    std::fs::write(&bad, &b).expect("write");
    let target = out.join("never.hex");
    let o = export(&bad, &target, &["--format", "ihex"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!target.exists());
    let _ = std::fs::remove_dir_all(out);
}
