//! Hardware in the loop, end to end: the real simulator as the robot, the real runtime as
//! the controller — in process, in a second process over TCP, and as firmware under QEMU.

mod common;

use common::{compact_gnn_blob, exe, json, root, strider};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn dir(name: &str) -> PathBuf {
    common::dir(&format!("hil-{name}"))
}

/// A policy that hops a little: a short MLP run on the reference Hopper with CleanRL's
/// settings (trained once).
fn mlp_blob() -> &'static Path {
    static BLOB: OnceLock<PathBuf> = OnceLock::new();
    BLOB.get_or_init(|| {
        let out = dir("mlp");
        let o = strider(&[
            "train",
            "--config",
            "configs/hopper-mlp.toml",
            "--method",
            "mlp",
            "--tasks",
            "hopper-00:concrete",
            "--steps",
            "16384",
            "--seed",
            "2",
            "--out",
            out.to_str().expect("utf8"),
            "--quiet",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out.join("policy.blob")
    })
}

/// A compact GNN-embedding over the training split (the point is the forward pass, not
/// the skill).
fn gnn_blob() -> &'static Path {
    compact_gnn_blob()
}

fn hil(blob: &Path, extra: &[&str]) -> Value {
    let mut args = vec![
        "hil",
        "--policy",
        blob.to_str().expect("utf8"),
        "--task",
        "hopper-00:concrete",
        "--json",
    ];
    args.extend_from_slice(extra);
    json(&strider(&args))
}

fn u(v: &Value, path: &[&str]) -> u64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_u64()
        .unwrap_or_else(|| panic!("{path:?} is not a count in {v}"))
}

#[test]
fn inproc_hil_gives_exactly_the_returns_of_eval() {
    let blob = mlp_blob();
    let eval = json(&strider(&[
        "eval",
        "--policy",
        blob.to_str().expect("utf8"),
        "--tasks",
        "hopper-00:concrete",
        "--episodes",
        "3",
        "--json",
    ]));
    let h = hil(blob, &["--episodes", "3"]);
    for key in ["mean_return", "mean_length"] {
        let (a, b) = (eval[0][key].as_f64(), h[key].as_f64());
        assert_eq!(
            a.map(f64::to_bits),
            b.map(f64::to_bits),
            "{key}: eval {a:?} vs hil {b:?}"
        );
    }
    assert_eq!(u(&h, &["deadline_misses"]), 0);
    assert_eq!(u(&h, &["faults_raised"]), 0);
    assert_eq!(u(&h, &["frames_rejected"]), 0);
    assert_eq!(
        u(&h, &["controller", "policy_ticks"]),
        u(&h, &["cycles"]),
        "one policy tick per cycle"
    );
}

#[test]
fn injected_faults_are_survived_counted_and_every_corrupted_frame_rejected() {
    let blob = mlp_blob();
    let clean = hil(blob, &["--episodes", "3"]);
    // No hold past the sensor timeout, so that lost frames reach the safe state.
    let args = [
        "--episodes",
        "3",
        "--drop-pct",
        "5",
        "--corrupt-pct",
        "1",
        "--hold-periods",
        "0",
    ];
    let h = hil(blob, &args);
    let to_ctrl = &h["injected"]["to_controller"];
    let to_robot = &h["injected"]["to_robot"];
    assert!(
        u(to_ctrl, &["corrupted"]) > 0 && u(to_robot, &["dropped"]) > 0,
        "{h}"
    );
    // Every corrupted frame is rejected (a flip that makes a 0x00 splits one into two) …
    assert!(u(&h, &["controller", "rejected_frames"]) >= u(to_ctrl, &["corrupted"]));
    assert!(u(&h, &["frames_rejected"]) >= u(to_robot, &["corrupted"]));
    // … and none gets through: exactly the intact frames are accepted.
    assert_eq!(
        u(&h, &["controller", "messages"]),
        u(to_ctrl, &["frames"]) - u(to_ctrl, &["dropped"]) - u(to_ctrl, &["corrupted"])
    );
    assert_eq!(
        u(&h, &["frames_received"]),
        u(to_robot, &["frames"]) - u(to_robot, &["dropped"]) - u(to_robot, &["corrupted"])
    );
    assert_eq!(u(&h, &["frames_sent"]), u(to_ctrl, &["frames"]));
    // The safe state is entered and left as specified: every fault the robot saw ended in
    // a return to Running (or the run ended while safe).
    // (The robot sees them through status frames, which the injector may drop too.)
    let (faults, recovered) = (u(&h, &["faults_raised"]), u(&h, &["recoveries"]));
    assert!(faults >= 1 && recovered >= 1, "{h}");
    assert!(u(&h, &["controller", "faults"]) >= faults, "{h}");
    assert!(
        u(&h, &["safe_cycles"]) >= 1,
        "the robot applied the safe action: {h}"
    );
    assert!(u(&h, &["deadline_misses"]) > 0);
    assert!(h["mean_return"].as_f64().expect("return").is_finite());
    assert!(clean["mean_return"].as_f64().expect("return").is_finite());
    // Seeded: the same faults again give the same run.
    let again = hil(blob, &args);
    assert_eq!(again["mean_return"], h["mean_return"]);
    assert_eq!(again["injected"], h["injected"]);
    // The default hold rides out what stopped the robot above: Degraded ticks instead.
    let held = hil(blob, &args[..6]);
    let c = &held["controller"];
    assert!(u(c, &["degraded_ticks"]) > 0, "{held}");
    assert!(
        u(c, &["held_readings"]) >= u(c, &["degraded_ticks"]),
        "{held}"
    );
    assert!(
        u(c, &["faults"]) < u(&h, &["controller", "faults"]),
        "{held}"
    );
}

#[test]
fn capture_is_a_candump_log_of_every_frame() {
    let d = dir("capture");
    let log = d.join("bus.log");
    let h = hil(
        mlp_blob(),
        &["--episodes", "1", "--capture", log.to_str().expect("utf8")],
    );
    let text = std::fs::read_to_string(&log).expect("capture written");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines.len() as u64,
        u(&h, &["frames_sent"]) + u(&h, &["frames_received"])
    );
    for l in &lines {
        // (seconds.micros) can0 ID#HEX
        let (t, rest) = l.split_once(") can0 ").expect("candump line");
        assert!(t.starts_with('(') && t.contains('.'), "{l}");
        let (id, data) = rest.split_once('#').expect("id#data");
        assert_eq!(id.len(), 3, "{l}");
        assert!(
            u16::from_str_radix(id, 16).is_ok() && data.len() % 2 == 0,
            "{l}"
        );
    }
    assert!(
        lines.iter().any(|l| l.contains(" 190#")),
        "base pose frames"
    );
    assert!(lines.iter().any(|l| l.contains(" 200#")), "command frames");
}

fn spawn_controller(blob: &Path) -> (Child, String) {
    let mut cmd = Command::new(exe());
    cmd.args([
        "controller",
        "--listen",
        "127.0.0.1:0",
        "--json",
        "--policy",
    ])
    .arg(blob);
    common::spawn_announcing(&mut cmd, "listening on ")
}

fn wait_exit(c: &mut Child, within: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + within;
    loop {
        if let Some(s) = c.try_wait().expect("wait") {
            return s;
        }
        if Instant::now() > deadline {
            let _ = c.kill();
            panic!("did not exit within {within:?}: something hangs");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn tcp_runs_across_two_processes() {
    let _timing = wall_clock();
    let h = hil(mlp_blob(), &["--transport", "tcp", "--episodes", "1"]);
    assert_eq!(u(&h, &["cycles"]), u(&h["episodes"][0], &["length"]));
    let ctrl = &h["controller"];
    assert!(
        ctrl["ended"].as_str().expect("ended").contains("closed"),
        "{ctrl}"
    );
    // Every cycle's sensors reached the other process and were answered.
    assert!(
        u(ctrl, &["counters", "policy_ticks"]) >= u(&h, &["cycles"]) - u(&h, &["deadline_misses"])
    );
    assert!(u(&h, &["round_trip_us", "samples"]) > 0);
}

/// `strider hil` over TCP to a controller at `addr`, for long enough to be killed.
fn spawn_robot(addr: &str) -> Child {
    Command::new(exe())
        .args(["hil", "--transport", "tcp", "--episodes", "50", "--json"])
        .args([
            "--task",
            "hopper-00:concrete",
            "--connect",
            addr,
            "--policy",
        ])
        .arg(mlp_blob())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("robot starts")
}

#[test]
fn killing_the_controller_ends_the_robot_cleanly() {
    let (mut c, addr) = spawn_controller(mlp_blob());
    let mut robot = spawn_robot(&addr);
    std::thread::sleep(Duration::from_millis(800));
    c.kill().expect("kill controller");
    let _ = c.wait();
    let status = wait_exit(&mut robot, Duration::from_secs(10));
    let out = robot.wait_with_output().expect("output");
    assert!(!status.success(), "the robot reports the lost controller");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("closed the link") || err.contains("silent"),
        "{err}"
    );
    // The partial report is still printed.
    let v: Value = serde_json::from_str(&String::from_utf8_lossy(&out.stdout)).expect("json");
    assert!(u(&v, &["cycles"]) > 0);
    assert!(v["error"].is_string());
}

#[test]
fn killing_the_robot_ends_the_controller_cleanly() {
    let (mut c, addr) = spawn_controller(mlp_blob());
    let mut robot = spawn_robot(&addr);
    std::thread::sleep(Duration::from_millis(800));
    robot.kill().expect("kill robot");
    let _ = robot.wait();
    let status = wait_exit(&mut c, Duration::from_secs(10));
    assert!(status.success());
    let mut out = String::new();
    std::io::Read::read_to_string(&mut c.stdout.take().expect("stdout"), &mut out).expect("read");
    let v: Value = serde_json::from_str(&out).expect("json");
    assert!(v["ended"].as_str().expect("ended").contains("robot"), "{v}");
    assert!(u(&v, &["counters", "policy_ticks"]) > 10);
}

/// Builds the firmware (a no-op when it is fresh) and returns the ELF, where `strider`
/// itself finds it (`CARGO_TARGET_DIR` honoured).
fn firmware() -> PathBuf {
    static ELF: OnceLock<PathBuf> = OnceLock::new();
    ELF.get_or_init(|| strider::hil::default_firmware().unwrap_or_else(|e| panic!("{e:#}")))
        .clone()
}

/// Command frames (id and data, no time) of a capture, in order, each once: the controller
/// sends copies of every command, and how many copies of the last tick's the robot read
/// before it stopped listening depends on the link's timing.
fn commands(log: &Path) -> Vec<String> {
    let mut seen = std::collections::HashSet::new();
    std::fs::read_to_string(log)
        .expect("capture")
        .lines()
        .filter_map(|l| l.split_once(") can0 ").map(|(_, f)| f.to_string()))
        .filter(|f| f.starts_with("20") && seen.insert(f.clone()))
        .collect()
}

/// Held by the tests whose two ends run on the wall clock, so they do not load the
/// machine under each other.
fn wall_clock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Whether the controller left the running state during a captured run (a Status frame,
/// id 0x0A0, whose state byte is not Running, after the first that is — a blob of several
/// skeletons reports Ready when the task moves it to another one): on a loaded host the
/// emulator or the robot stand-in can stall for a few periods, and the controller then
/// rightly holds or stops.
fn controller_was_disturbed(log: &Path) -> bool {
    std::fs::read_to_string(log)
        .expect("capture")
        .lines()
        .filter_map(|l| l.split_once(") can0 0A0#").map(|(_, d)| d.to_string()))
        .skip_while(|d| !d.starts_with("02"))
        .any(|d| !d.starts_with("02"))
}

#[test]
fn qemu_firmware_acts_bit_identically_to_the_host_runtime() {
    let elf = firmware();
    let d = dir("qemu");
    for (name, blob) in [("gnn", gnn_blob()), ("mlp", mlp_blob())] {
        let host_log = d.join(format!("{name}-host.log"));
        let fw_log = d.join(format!("{name}-qemu.log"));
        let host = hil(
            blob,
            &[
                "--episodes",
                "1",
                "--capture",
                host_log.to_str().expect("utf8"),
            ],
        );
        assert!(!controller_was_disturbed(&host_log), "{name}: host run");
        // The firmware's clock is QEMU's, which follows the host's while the core idles:
        // a run the machine's load disturbed (visible in the capture) is repeated.
        let mut attempts = 0;
        let fw = loop {
            attempts += 1;
            let _timing = wall_clock();
            let fw = hil(
                blob,
                &[
                    "--episodes",
                    "1",
                    "--transport",
                    "qemu",
                    "--firmware",
                    elf.to_str().expect("utf8"),
                    "--capture",
                    fw_log.to_str().expect("utf8"),
                ],
            );
            if !controller_was_disturbed(&fw_log) {
                break fw;
            }
            assert!(
                attempts < 4,
                "{name}: every QEMU run was disturbed by the host's load: {fw}"
            );
            eprintln!("{name}: the host's load disturbed QEMU run {attempts}; repeating");
        };
        // The full episode ran, and every action the firmware computed is the host's, bit
        // for bit (the capture holds the f32 bytes of every command).
        assert_eq!(fw["episodes"], host["episodes"], "{name}");
        assert_eq!(u(&fw, &["deadline_misses"]), 0, "{name}");
        let (a, b) = (commands(&host_log), commands(&fw_log));
        assert!(!a.is_empty());
        assert_eq!(a, b, "{name}: command frames differ");
        let f = &fw["firmware"];
        let per_tick = f["instructions_per_systick"].as_f64().expect("calibration");
        assert!(
            (per_tick - 40.0).abs() < 0.5,
            "25 MHz SysTick under icount: {f}"
        );
        assert!(
            u(f, &["instructions_per_step", "p50"]) > u(f, &["macs_per_step"]),
            "{f}"
        );
        assert!(u(f, &["stack_high_water_bytes"]) > 256, "{f}");
        assert!(u(f, &["static_ram_bytes"]) < 128 * 1024, "{f}");
        // The controller is most of the static RAM: a stack above it means a copy of the
        // controller was built on the stack on the way to its static.
        assert!(
            u(f, &["stack_high_water_bytes"]) < u(f, &["static_ram_bytes"]),
            "{f}"
        );
        assert_eq!(
            u(f, &["blob_flash_bytes"]),
            std::fs::metadata(blob).expect("blob").len()
        );
    }
}

/// The firmware's boot-time probe vectors (`probe` lines of its log) for `blob`.
fn firmware_probes(elf: &Path, blob: &Path, log: &Path) -> Vec<String> {
    let _ = std::fs::remove_file(log);
    let mut qemu = Command::new("qemu-system-arm")
        .args(["-machine", "mps2-an386", "-cpu", "cortex-m4"])
        .args(["-nographic", "-monitor", "none", "-icount", "shift=0"])
        .arg("-kernel")
        .arg(elf)
        .arg("-device")
        .arg(format!(
            "loader,file={},addr=0x00100000,force-raw=on",
            blob.display()
        ))
        .args(["-serial", "null", "-serial"])
        .arg(format!("file:{}", log.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("qemu-system-arm runs");
    let start = Instant::now();
    let text = loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if text.contains("probe done") || start.elapsed() > Duration::from_secs(60) {
            break text;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let _ = qemu.kill();
    let _ = qemu.wait();
    assert!(text.contains("probe done"), "no probe vectors: {text}");
    text.lines()
        .filter(|l| l.starts_with("probe ") && *l != "probe done")
        .map(str::to_string)
        .collect()
}

#[test]
fn qemu_firmware_probe_vectors_are_the_host_runtimes_bits() {
    use strider_runtime::blob::{Policy, MAX_OBS};
    use strider_runtime::model::{forward, probe_for, Workspace, PROBE_CASES};
    let elf = firmware();
    let d = dir("probe");
    // Random policies of the golden blobs (a version-2 blob with a two-layer feature
    // update, a version-4 blob with node embeddings): half the probe cases drive pre-activations past tanh's clamp, the
    // assembly's rarer path.
    // And a version-3 blob of three skeletons (the probes reach robots of its first two).
    let blobs = [
        "gnn-compact",
        "gnn-paper",
        "mlp",
        "gnn-feature-mlp",
        "gnn-node-embed",
    ]
    .map(|name| {
        let path = root().join(format!("runtime/tests/data/golden-{name}.blob"));
        (name, path)
    })
    .into_iter()
    .chain([("mixed", mixed_blob().to_path_buf())]);
    for (name, blob) in blobs {
        let got = firmware_probes(&elf, &blob, &d.join(format!("{name}.log")));
        let bytes = std::fs::read(&blob).expect("blob");
        let p = Policy::from_bytes(&bytes).expect("valid blob");
        let mut ws = Box::new(Workspace::new());
        let want: Vec<String> = (0..PROBE_CASES)
            .map(|case| {
                let mut obs = [0.0f32; MAX_OBS];
                let (r, g, len) = probe_for(&p, case, &mut obs);
                let mut a = [0.0f32; 16];
                let n = forward(&p, &mut ws, &obs[..len], r, g, &mut a).expect("forward");
                let bits: String = a[..n]
                    .iter()
                    .map(|x| format!(" {:08x}", x.to_bits()))
                    .collect();
                format!("probe {case} {r} {g}{bits}")
            })
            .collect();
        assert_eq!(got, want, "{name}: firmware and host actions differ");
    }
}

#[test]
fn terrain_course_switches_the_embedding_on_request_or_refuses_clearly() {
    let blob = gnn_blob();
    let b = blob.to_str().expect("utf8");
    let base = [
        "hil",
        "--policy",
        b,
        "--task",
        "hopper-00:ice-grass-concrete",
        "--json",
    ];
    // Plainly, the course's own (never trained) embedding row, unswitched.
    assert_eq!(u(&json(&strider(&base)), &["task_switches"]), 0);
    let mut args = base.to_vec();
    args.push("--switch-env");
    let v = json(&strider(&args));
    assert!(v["task_switches"].is_u64(), "{v}");
    // A lag past each boundary is a distance; without --switch-env it is a usage error.
    args.extend(["--switch-lag-m", "0.3"]);
    assert!(json(&strider(&args))["task_switches"].is_u64());
    let lag = [
        "hil",
        "--policy",
        b,
        "--task",
        "hopper-00:ice",
        "--switch-lag-m",
        "0.3",
    ];
    assert_eq!(
        strider(&lag).status.code(),
        Some(2),
        "a lag needs --switch-env"
    );
    let mut args = base.to_vec();
    args.extend(["--switch-env", "--switch-lag-m", "-1"]);
    assert_eq!(strider(&args).status.code(), Some(2), "a negative lag");
    let mut args = base.to_vec();
    args.extend(["--env-ground", "grass"]);
    let v = json(&strider(&args));
    assert_eq!(u(&v, &["task_switches"]), 0);
    args.push("--switch-env");
    assert_eq!(
        strider(&args).status.code(),
        Some(2),
        "the two exclude each other (a usage error)"
    );
    // A ground without segments has nothing to switch.
    let o = strider(&[
        "hil",
        "--policy",
        b,
        "--task",
        "hopper-00:ice",
        "--switch-env",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no terrain segments"));
    // Easing each switch in: for the controller this command runs, in process or the
    // `strider controller` it starts for tcp; a firmware's or another process's controller
    // is not this command's to set.
    let mut args = base.to_vec();
    args.extend(["--switch-env", "--ground-blend-cycles", "5"]);
    assert!(json(&strider(&args))["task_switches"].is_u64());
    args.extend(["--transport", "tcp"]);
    let v = json(&strider(&args));
    assert!(v["error"].is_null(), "{v}");
    let mut args = base.to_vec();
    args.extend(["--ground-blend-cycles", "5", "--transport", "qemu"]);
    let o = strider(&args);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("give it to that controller"));
}

/// Peak resident memory of process `pid`, kB (`VmHWM` of /proc; Linux).
fn peak_rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// 100 MiB without a frame delimiter: the controller's memory stays bounded (its reader
/// queue drops and counts what overflows), and it ends cleanly with its report when the
/// link closes.
#[test]
fn a_flood_without_delimiters_keeps_the_controller_bounded() {
    use std::io::Write;
    let (mut c, addr) = spawn_controller(gnn_blob());
    let start = peak_rss_kb(c.id());
    if start.is_none() {
        eprintln!("skipped: no /proc/PID/status to read memory from");
        let _ = c.kill();
        return;
    }
    let mut s = std::net::TcpStream::connect(&addr).expect("connects");
    let chunk = vec![0x55u8; 1 << 20];
    for _ in 0..100 {
        if s.write_all(&chunk).is_err() {
            break;
        }
    }
    let peak = peak_rss_kb(c.id()).expect("still running");
    drop(s);
    let status = wait_exit(&mut c, Duration::from_secs(20));
    let mut out = String::new();
    std::io::Read::read_to_string(c.stdout.as_mut().expect("stdout"), &mut out).expect("report");
    assert!(status.success(), "{out}");
    let v: Value = serde_json::from_str(&out).expect("json report");
    assert!(
        peak < start.unwrap_or(0) + 32 * 1024,
        "peak RSS {peak} kB from {start:?} kB under a 100 MiB flood"
    );
    assert!(v["rx_overflow_bytes"].is_u64(), "{v}");
    eprintln!(
        "flood: peak RSS {peak} kB (from {start:?}), {} bytes dropped at the queue",
        v["rx_overflow_bytes"]
    );
}

/// A version-3 blob with random weights over the mixed pool's 60 robots: one graph each for
/// the Hopper, the Walker2d and the HalfCheetah (written once).
fn mixed_blob() -> &'static Path {
    static BLOB: OnceLock<PathBuf> = OnceLock::new();
    BLOB.get_or_init(|| {
        let pool = strider_sim::family::Pool::load(&root().join("sim/data/mixed-pool.toml"))
            .expect("mixed pool");
        let robots: Vec<(String, strider_sim::robot::RobotDesc)> = pool
            .family
            .robots
            .iter()
            .map(|(_, r)| (r.name.clone(), r.clone()))
            .collect();
        let shape = strider::blob_writer::Shape::gnn_compact();
        let bytes =
            strider::blob_writer::random_mixed_blob(&robots, &shape, &pool.ground_names(), 7)
                .expect("mixed blob");
        let path = dir("mixed-blob").join("mixed.blob");
        std::fs::write(&path, bytes).expect("write");
        path
    })
}

/// One GNN blob drives every skeleton: in process, over TCP and as firmware under QEMU,
/// where the firmware's actions are the host's bit for bit, for the Walker2d (6 joints,
/// 8 ms) and the HalfCheetah (6 joints, 50 ms) of the same blob as its Hopper's.
#[test]
fn a_mixed_blob_drives_each_skeleton_on_every_transport() {
    let blob = mixed_blob();
    let b = blob.to_str().expect("utf8");
    let o = strider(&["inspect", b, "--json"]);
    let v = json(&o);
    assert_eq!(v["format_version"], 3, "{v}");
    let graphs = v["graphs"].as_array().expect("graphs");
    let joints: Vec<u64> = graphs
        .iter()
        .map(|g| g["joints"].as_u64().expect("joints"))
        .collect();
    assert_eq!(joints, [3, 6, 6], "{v}");
    let elf = firmware();
    let d = dir("mixed");
    for (task, period) in [
        ("walker2d-00:concrete", 8000),
        ("half-cheetah-00:concrete", 50000),
    ] {
        let run = |transport: &str, log: &Path| {
            let mut args = vec![
                "hil",
                "--policy",
                b,
                "--task",
                task,
                "--pool",
                "sim/data/mixed-pool.toml",
                "--max-steps",
                "40",
                "--transport",
                transport,
                "--capture",
                log.to_str().expect("utf8"),
                "--json",
            ];
            if transport == "qemu" {
                args.extend(["--firmware", elf.to_str().expect("utf8")]);
            }
            json(&strider(&args))
        };
        let name = task.split(':').next().expect("robot");
        let host_log = d.join(format!("{name}-host.log"));
        let host = run("inproc", &host_log);
        assert_eq!(host["period_us"], period, "{host}");
        assert_eq!(u(&host, &["deadline_misses"]), 0, "{name}: {host}");
        let joints_commanded: std::collections::BTreeSet<String> = commands(&host_log)
            .iter()
            .map(|f| f[..3].to_string())
            .collect();
        assert_eq!(
            joints_commanded.len(),
            6,
            "{name}: one command id per joint"
        );
        let _timing = wall_clock();
        // Over TCP both ends run on the wall clock: a loaded host can delay a frame past its
        // deadline, so the episode is checked whole, not bit for bit.
        let tcp = run("tcp", &d.join(format!("{name}-tcp.log")));
        assert!(tcp["error"].is_null(), "{name}: {tcp}");
        assert_eq!(
            tcp["episodes"].as_array().map(Vec::len),
            Some(1),
            "{name}: {tcp}"
        );
        assert_eq!(tcp["period_us"], period, "{name}: {tcp}");
        assert_eq!(u(&tcp, &["frames_rejected"]), 0, "{name}: {tcp}");
        let mut attempts = 0;
        let fw_log = d.join(format!("{name}-qemu.log"));
        let fw = loop {
            attempts += 1;
            let fw = run("qemu", &fw_log);
            if !controller_was_disturbed(&fw_log) {
                break fw;
            }
            assert!(attempts < 4, "{name}: every QEMU run was disturbed: {fw}");
        };
        assert_eq!(fw["episodes"], host["episodes"], "{name}");
        let (a, b) = (commands(&host_log), commands(&fw_log));
        assert!(!a.is_empty());
        assert_eq!(a, b, "{name}: command frames differ");
    }
}

/// A committed policy trained on courses (`docs/results/ablations`), with a ground
/// estimator fitted on a few rollouts (once).
fn estimator_blob() -> &'static Path {
    static BLOB: OnceLock<PathBuf> = OnceLock::new();
    BLOB.get_or_init(|| {
        let out = dir("estimator-blob").join("estimating.blob");
        let policy = root().join("docs/results/ablations/runs/courses-5m-s1/policy.blob");
        let v = json(&strider(&[
            "estimator",
            "--policy",
            policy.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
            "--episodes",
            "1",
            "--course-episodes",
            "1",
            "--epochs",
            "4",
            "--json",
        ]));
        assert_eq!(v["format_version"], 5, "{v}");
        assert!(u(&v, &["estimator_macs"]) > 0, "{v}");
        let rounds = v["rounds"].as_array().expect("rounds");
        assert_eq!(rounds.len(), 2, "{v}");
        // Four grounds: chance is 0.25.
        let held_out = rounds[1]["held_out_accuracy"].as_f64().expect("accuracy");
        assert!(held_out > 0.35, "the estimator learnt nothing: {v}");
        out
    })
}

#[test]
fn a_controller_estimating_the_ground_acts_alike_in_process_and_on_qemu() {
    let blob = estimator_blob();
    let d = dir("estimator");
    let run = |transport: &str, log: &Path| {
        let mut args = vec![
            "--task",
            "hopper-03:ice-grass-concrete",
            "--switch-env",
            "estimate",
            "--episodes",
            "1",
            "--transport",
            transport,
            "--capture",
            log.to_str().expect("utf8"),
        ];
        let elf = firmware();
        if transport == "qemu" {
            args.extend(["--firmware", elf.to_str().expect("utf8")]);
        }
        let mut v = vec!["hil", "--policy", blob.to_str().expect("utf8"), "--json"];
        v.extend(args);
        json(&strider(&v))
    };
    let host_log = d.join("host.log");
    let host = run("inproc", &host_log);
    let g = &host["ground_estimates"];
    assert_eq!(g["cycles"], host["cycles"], "every cycle scored: {host}");
    let accuracy = g["accuracy"].as_f64().expect("accuracy");
    assert!((0.0..=1.0).contains(&accuracy), "{host}");
    assert_eq!(u(&host, &["task_switches"]), 0, "no ground label is sent");
    let estimates = |log: &Path| -> Vec<String> {
        std::fs::read_to_string(log)
            .expect("capture")
            .lines()
            .filter_map(|l| l.split_once(") can0 0A1#").map(|(_, f)| f.to_string()))
            .collect()
    };
    assert!(!estimates(&host_log).is_empty(), "GroundEstimate frames");
    let mut attempts = 0;
    let fw_log = d.join("qemu.log");
    let fw = loop {
        attempts += 1;
        let _timing = wall_clock();
        let fw = run("qemu", &fw_log);
        if !controller_was_disturbed(&fw_log) {
            break fw;
        }
        assert!(attempts < 4, "every QEMU run was disturbed: {fw}");
    };
    assert_eq!(fw["episodes"], host["episodes"]);
    assert_eq!(
        commands(&host_log),
        commands(&fw_log),
        "command frames differ"
    );
    assert_eq!(estimates(&host_log), estimates(&fw_log), "estimates differ");
    assert_eq!(fw["ground_estimates"], host["ground_estimates"]);
}

#[test]
fn an_estimator_changes_nothing_of_the_labelled_policy() {
    let blob = estimator_blob();
    let policy = root().join("docs/results/ablations/runs/courses-5m-s1/policy.blob");
    let args = |b: &Path| -> Value {
        json(&strider(&[
            "hil",
            "--policy",
            b.to_str().expect("utf8"),
            "--task",
            "hopper-03:ice-grass-concrete",
            "--switch-env",
            "--episodes",
            "2",
            "--json",
        ]))
    };
    let (a, b) = (args(blob), args(&policy));
    assert_eq!(a["episodes"], b["episodes"]);
    assert!(a["ground_estimates"].is_null(), "{a}");
    // Estimating needs an estimator.
    let o = strider(&[
        "hil",
        "--policy",
        policy.to_str().expect("utf8"),
        "--task",
        "hopper-03:ice-grass-concrete",
        "--switch-env",
        "estimate",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no ground estimator"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
