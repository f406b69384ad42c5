//! CAN links end to end: `strider controller --can` and `strider hil --transport` over an
//! slcan (Lawicel) serial line — a pseudo-terminal pair from socat standing in for two USB
//! adapters on one bus — and over SocketCAN where the machine has a `vcan0`.

mod common;

use common::{exe, json, root, stderr, strider};
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A trained multitask policy from the committed results: it hops full episodes.
fn hopping_blob() -> PathBuf {
    root().join("docs/results/multitask/runs/gnn-embedding-s3/policy.blob")
}

/// Two linked pseudo-terminals (socat), killed on drop.
struct PtyPair {
    socat: Child,
    a: PathBuf,
    b: PathBuf,
}

impl PtyPair {
    /// `None` (with the reason printed) where socat is not installed.
    fn open(name: &str) -> Option<PtyPair> {
        let d = common::dir(&format!("can-{name}"));
        let (a, b) = (d.join("a"), d.join("b"));
        let spawned = Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", a.display()))
            .arg(format!("pty,raw,echo=0,link={}", b.display()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn();
        let Ok(socat) = spawned else {
            eprintln!("skipped: socat is not installed (apt-get install socat)");
            return None;
        };
        let deadline = Instant::now() + Duration::from_secs(5);
        while !(a.exists() && b.exists()) {
            assert!(Instant::now() < deadline, "socat made no pty pair");
            std::thread::sleep(Duration::from_millis(10));
        }
        Some(PtyPair { socat, a, b })
    }
}

impl Drop for PtyPair {
    fn drop(&mut self) {
        let _ = self.socat.kill();
        let _ = self.socat.wait();
    }
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf8")
}

/// `strider controller --can LINK` in lock-step settings (a set waits up to a second for
/// all its frames, so a loaded machine's stalls do not hold readings; readings stay fresh
/// for three), ending 2 s after the bus falls silent.
fn spawn_controller(link: &str, blob: &Path) -> Child {
    let mut cmd = Command::new(exe());
    cmd.args([
        "controller",
        "--can",
        link,
        "--json",
        "--tick",
        "sensor-set",
    ])
    .args(["--set-wait-ms", "1000", "--sensor-timeout-ms", "3000"])
    .args(["--idle-timeout-s", "2", "--policy"])
    .arg(blob);
    common::spawn_announcing(&mut cmd, "on bus ").0
}

/// `strider hil` on `link`, lock-step (the robot waits up to 100 ms for each cycle's
/// commands): its JSON report.
fn hil_over(link: &str, blob: &Path, task: &str) -> Value {
    json(&strider(&[
        "hil",
        "--transport",
        link,
        "--policy",
        path(blob),
        "--task",
        task,
        "--deadline-ms",
        "100",
        "--json",
    ]))
}

/// The controller's closing JSON report, waiting for it to end (within `within`).
fn report(mut c: Child, within: Duration) -> Value {
    let deadline = Instant::now() + within;
    while c.try_wait().expect("wait").is_none() {
        if Instant::now() > deadline {
            let _ = c.kill();
            panic!("the controller did not end within {within:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut out = String::new();
    std::io::Read::read_to_string(c.stdout.as_mut().expect("stdout"), &mut out).expect("read");
    serde_json::from_str(&out).unwrap_or_else(|_| panic!("not a JSON report: {out}"))
}

fn eval_return(blob: &Path, task: &str) -> f64 {
    let v = json(&strider(&[
        "eval",
        "--policy",
        path(blob),
        "--tasks",
        task,
        "--episodes",
        "1",
        "--json",
    ]));
    v[0]["mean_return"]
        .as_f64()
        .unwrap_or_else(|| panic!("no mean_return in {v}"))
}

/// The robot stand-in and the controller, each on its own end of an slcan line: a full
/// episode with exactly `strider eval`'s return, every frame translated, none skipped.
#[test]
fn slcan_runs_a_full_episode_with_the_return_of_eval() {
    let Some(pty) = PtyPair::open("episode") else {
        return;
    };
    let blob = hopping_blob();
    let task = "hopper-03:concrete";
    let ctrl = spawn_controller(&format!("slcan:{}", path(&pty.a)), &blob);
    let link = format!("slcan:{}@1000000", path(&pty.b));
    let h = hil_over(&link, &blob, task);
    let c = report(ctrl, Duration::from_secs(20));
    assert_eq!(h["transport"], link.as_str());
    assert_eq!(h["episodes"][0]["length"], 1000, "{h}");
    assert_eq!(h["mean_return"].as_f64(), Some(eval_return(&blob, task)));
    assert_eq!(h["deadline_misses"], 0, "{h}");
    for side in [&h["can"], &c["can"]] {
        for k in ["unsent_frames", "foreign_frames", "malformed_lines"] {
            assert_eq!(side[k], 0, "{k}: {side}");
        }
    }
    assert!(
        c["ended"].as_str().expect("ended").contains("silent"),
        "{c}"
    );
    assert_eq!(c["counters"]["messages"], h["frames_sent"], "{c}");
    assert!(c["counters"]["policy_ticks"].as_u64() >= Some(1000), "{c}");
}

/// Another node's frames, malformed lines and an adapter's replies share the line with
/// the protocol: the controller skips and counts them, and ends cleanly on silence.
#[test]
fn slcan_skips_and_counts_what_is_not_the_protocol() {
    let Some(pty) = PtyPair::open("foreign") else {
        return;
    };
    let ctrl = spawn_controller(&format!("slcan:{}", path(&pty.a)), &hopping_blob());
    let mut peer = std::fs::OpenOptions::new()
        .write(true)
        .open(&pty.b)
        .expect("open the other end");
    // An extended frame, a remote frame, an unknown id, a Sync of the wrong length, two
    // malformed lines, an acknowledgement, a bell, then one good TaskSelect.
    peer.write_all(b"T1234567820011\rr1802\rt7FF0\rt0801AA\rt18\rtZZZ0\rz\r\x07t0F0400000000\r")
        .expect("write");
    drop(peer);
    let c = report(ctrl, Duration::from_secs(10));
    assert_eq!(c["can"]["foreign_frames"], 4, "{c}");
    assert_eq!(c["can"]["malformed_lines"], 2, "{c}");
    assert_eq!(c["counters"]["messages"], 1, "{c}");
}

#[test]
fn bad_can_links_are_refused_clearly() {
    let blob = hopping_blob();
    for (args, says) in [
        (
            vec![
                "hil",
                "--transport",
                "slcan:/dev/null@123",
                "--task",
                "hopper-00:concrete",
            ],
            "500000",
        ),
        (
            vec!["hil", "--transport", "can0", "--task", "hopper-00:concrete"],
            "socketcan:IFACE",
        ),
        (
            vec!["controller", "--can", "slcan:/nonexistent/tty"],
            "cannot open the slcan adapter on /nonexistent/tty",
        ),
        (vec!["controller", "--can", "socketcan:nosuch7"], "nosuch7"),
        (vec!["controller"], "--listen"),
    ] {
        let mut full = args.clone();
        full.extend(["--policy", path(&blob)]);
        let o = strider(&full);
        assert!(!o.status.success(), "{full:?} succeeded");
        assert!(stderr(&o).contains(says), "{full:?}: {}", stderr(&o));
    }
}

/// Whether this machine has the SocketCAN interface `iface`, or why not.
fn socketcan_available(iface: &str) -> Result<(), String> {
    if !cfg!(target_os = "linux") {
        return Err("SocketCAN exists on Linux only".into());
    }
    if Path::new("/sys/class/net").join(iface).exists() {
        Ok(())
    } else {
        Err(format!(
            "no network interface {iface} (create one with `modprobe vcan && ip link add dev {iface} type vcan && ip link set up {iface}`)"
        ))
    }
}

/// SocketCAN on `vcan0`, where the kernel provides it (`modprobe vcan; ip link add dev
/// vcan0 type vcan; ip link set up vcan0`); otherwise the reason is printed.
#[test]
fn socketcan_runs_an_episode_where_vcan0_exists() {
    if let Err(why) = socketcan_available("vcan0") {
        eprintln!("skipped: {why}");
        return;
    }
    let blob = hopping_blob();
    let task = "hopper-03:concrete";
    let ctrl = spawn_controller("socketcan:vcan0", &blob);
    let h = hil_over("socketcan:vcan0", &blob, task);
    let c = report(ctrl, Duration::from_secs(20));
    assert_eq!(h["mean_return"].as_f64(), Some(eval_return(&blob, task)));
    assert!(c["counters"]["policy_ticks"].as_u64() >= Some(1000), "{c}");
}
