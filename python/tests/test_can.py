"""strider on a CAN bus with python-can as the other side: the protocol's frames from Python,
python-can's candump reader on `strider hil --capture`, and a full episode over an slcan
line (a socat pseudo-terminal pair standing in for two USB adapters on one bus) with
python-can playing the robot against `strider controller` and the controller against
`strider hil` — each with exactly `strider eval`'s return."""

import json
import shutil
import subprocess
import time
from pathlib import Path

import can
import pytest

import strider
from test_strider import BLOB, ROOT, strider_bin

TASK = "hopper-11:concrete"  # a task the blob walks for all 1000 steps of its first episode
JOINTS = 3


def eval_return(task: str = TASK) -> float:
    out = subprocess.run(
        [str(strider_bin()), "eval", "--policy", str(BLOB), "--tasks", task, "--episodes", "1", "--json"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out)[0]["mean_return"]


def test_every_message_round_trips_and_bad_frames_say_why():
    messages = [
        {"type": "Sync", "cycle": 65535},
        {"type": "TaskSelect", "robot": 3, "ground": 1},
        {"type": "JointSensor", "joint": 2, "angle": 0.25, "velocity": -1.5},
        {"type": "BasePose", "z": 1.25, "pitch": -0.125},
        {"type": "BaseVelocity", "vx": 2.0, "vz": -0.5},
        {"type": "BaseRate", "pitch_rate": 3.0},
        {"type": "Command", "joint": 1, "effort": -0.75, "cycle": 9},
        {"type": "Heartbeat", "node": 1, "state": 2, "counter": 200},
        {"type": "Status", "state": 3, "fault": 1, "detail": 0x101, "cycle": 4, "faults": 2},
        {"type": "GroundEstimate", "ground": 2, "cycle": 77},
    ]
    ids = []
    for m in messages:
        can_id, data = strider.encode_can(m)
        assert strider.decode_can(can_id, data) == m
        ids.append(can_id)
    assert ids == [0x080, 0x0F0, 0x182, 0x190, 0x191, 0x192, 0x201, 0x701, 0x0A0, 0x0A1]
    with pytest.raises(ValueError, match="UnknownId"):
        strider.decode_can(0x7FF, b"")
    with pytest.raises(ValueError, match="BadLength"):
        strider.decode_can(0x080, b"\x01")
    with pytest.raises(ValueError, match="11-bit"):
        strider.decode_can(0x12345, b"")
    with pytest.raises(ValueError, match="needs the field `cycle`"):
        strider.encode_can({"type": "Sync"})
    with pytest.raises(ValueError, match="not a message type"):
        strider.encode_can({"type": "Launch"})


def test_python_can_reads_every_frame_of_a_capture(tmp_path):
    log = tmp_path / "bus.log"
    out = subprocess.run(
        [str(strider_bin()), "hil", "--policy", str(BLOB), "--task", TASK, "--capture", str(log), "--json"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    report = json.loads(out)
    frames = list(can.CanutilsLogReader(str(log)))
    assert len(frames) == report["frames_sent"] + report["frames_received"]
    assert all(not f.is_extended_id and f.channel == "can0" for f in frames)
    for f in frames:
        strider.decode_can(f.arbitration_id, bytes(f.data))  # every frame is the protocol's
    ids = {f.arbitration_id for f in frames}
    assert {0x080, 0x0F0, 0x180, 0x190, 0x191, 0x192, 0x200, 0x701} <= ids
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps)


class PtyPair:
    """Two linked pseudo-terminals from socat: two slcan adapters on one bus."""

    def __init__(self, tmp: Path):
        if shutil.which("socat") is None:
            pytest.skip("socat is not installed (apt-get install socat)")
        self.a, self.b = tmp / "a", tmp / "b"
        self.proc = subprocess.Popen(
            ["socat", f"pty,raw,echo=0,link={self.a}", f"pty,raw,echo=0,link={self.b}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 5
        while not (self.a.exists() and self.b.exists()):
            assert time.monotonic() < deadline, "socat made no pty pair"
            time.sleep(0.01)

    def close(self):
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def pty(tmp_path):
    p = PtyPair(tmp_path)
    yield p
    p.close()


def slcan_bus(port: Path) -> can.BusABC:
    return can.Bus(interface="slcan", channel=str(port), bitrate=1_000_000, sleep_after_open=0)


def send(bus: can.BusABC, msg: dict) -> None:
    can_id, data = strider.encode_can(msg)
    bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


def test_python_can_robot_against_strider_controller(pty):
    controller = subprocess.Popen(
        [str(strider_bin()), "controller", "--can", f"slcan:{pty.a}", "--policy", str(BLOB),
         "--tick", "sensor-set", "--set-wait-ms", "1000", "--sensor-timeout-ms", "3000",
         "--idle-timeout-s", "2", "--json"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert controller.stderr.readline().startswith("on bus ")
    bus = slcan_bus(pty.b)
    try:
        robot, ground = strider.Policy(BLOB).rows(TASK)
        env = strider.make(TASK)
        env.reset(seed=strider.EVAL_SEED)
        first = bus.recv(timeout=5)  # the controller's boot heartbeat
        assert first is not None and strider.decode_can(first.arbitration_id, bytes(first.data))["type"] == "Heartbeat"
        ret, steps = 0.0, 0
        applied = {}  # joint -> controller cycle of the command applied last
        while True:
            while bus.recv(timeout=0) is not None:  # only this cycle's commands count
                pass
            if steps % 25 == 0:
                send(bus, {"type": "TaskSelect", "robot": robot, "ground": ground})
            send(bus, {"type": "Sync", "cycle": steps & 0xFFFF})
            for m in env.sensor_messages():
                send(bus, m)
            efforts = {}
            while len(efforts) < JOINTS:
                frame = bus.recv(timeout=2)
                assert frame is not None, f"no commands for cycle {steps}"
                m = strider.decode_can(frame.arbitration_id, bytes(frame.data))
                # Copies of a command already applied (the controller sends two) are skipped.
                if m["type"] == "Command" and applied.get(m["joint"]) != m["cycle"]:
                    applied[m["joint"]] = m["cycle"]
                    efforts[m["joint"]] = m["effort"]
                assert m["type"] != "Status" or m["state"] == 2, f"controller stopped: {m}"
            _, reward, terminated, truncated, _ = env.step([efforts[k] for k in range(JOINTS)])
            ret += reward
            steps += 1
            if terminated or truncated:
                break
    finally:
        bus.shutdown()
    out, _ = controller.communicate(timeout=20)
    report = json.loads(out)
    assert report["counters"]["policy_ticks"] >= steps
    assert report["can"]["foreign_frames"] == 0 and report["can"]["malformed_lines"] == 0
    assert steps == 1000
    assert ret == eval_return()


def test_python_can_controller_against_strider_hil(pty):
    robot = subprocess.Popen(
        [str(strider_bin()), "hil", "--transport", f"slcan:{pty.a}@1000000", "--policy", str(BLOB),
         "--task", TASK, "--deadline-ms", "100", "--json"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    bus = slcan_bus(pty.b)
    start = time.monotonic()

    def now_us() -> int:
        return int((time.monotonic() - start) * 1e6)

    ctrl = strider.Controller(str(BLOB), tick="sensor-set", set_wait_us=100_000, sensor_timeout_us=1_000_000)
    foreign = 0
    try:
        while robot.poll() is None:
            for can_id, data in ctrl.poll(now_us()):
                bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            wait = min(max(ctrl.poll_at() - now_us(), 0) / 1e6, 0.05)
            frame = bus.recv(timeout=wait)
            if frame is not None and not ctrl.on_frame(frame.arbitration_id, bytes(frame.data), now_us()):
                foreign += 1
            assert time.monotonic() - start < 60, "the episode did not end"
    finally:
        bus.shutdown()
    out, err = robot.communicate(timeout=20)
    assert robot.returncode == 0, err
    report = json.loads(out)
    assert report["episodes"][0]["length"] == 1000
    assert report["deadline_misses"] == 0
    assert report["mean_return"] == eval_return()
    assert ctrl.counters()["policy_ticks"] >= 1000
    assert foreign == 0


def test_controller_sends_the_configured_copies_of_each_command():
    env = strider.make(TASK)
    env.reset(seed=strider.EVAL_SEED)
    robot, ground = strider.Policy(BLOB).rows(TASK)

    def commands(**kwargs):
        ctrl = strider.Controller(str(BLOB), **kwargs)
        msgs = [{"type": "TaskSelect", "robot": robot, "ground": ground}] + env.sensor_messages()
        for m in msgs:
            ctrl.on_frame(*strider.encode_can(m), 0)
        out = [strider.decode_can(i, d) for i, d in ctrl.poll(ctrl.poll_at())]
        return [(m["joint"], m["effort"]) for m in out if m["type"] == "Command"]

    one, two = commands(command_repeat=1), commands()
    assert [j for j, _ in one] == [0, 1, 2]
    assert two == one + one, "two copies by default, joint after joint"
    assert commands(command_repeat=3, extrapolate_held=True) == one * 3
    with pytest.raises(ValueError, match="command_repeat 0: expected 1 to 3"):
        strider.Controller(str(BLOB), command_repeat=0)


def test_a_controller_without_a_ground_label_names_the_ground_itself():
    """A blob with a ground estimator: TaskSelect ground 65535 runs the policy on the
    ground the controller estimates and announces it in a GroundEstimate frame."""
    blob = ROOT / "docs/results/terrain/estimators/courses-5m-s1.blob"
    policy = strider.Policy(blob)
    assert policy.manifest["ground_estimator"]["window"] == 16
    assert strider.Policy(BLOB).manifest["ground_estimator"] is None
    env = strider.make("hopper-03:ice")
    env.reset(seed=strider.EVAL_SEED)
    robot, _ = policy.rows("hopper-03:ice")
    ctrl = strider.Controller(str(blob))
    msgs = [{"type": "TaskSelect", "robot": robot, "ground": 65535}] + env.sensor_messages()
    for m in msgs:
        ctrl.on_frame(*strider.encode_can(m), 0)
    out = [strider.decode_can(i, d) for i, d in ctrl.poll(ctrl.poll_at())]
    estimates = [m for m in out if m["type"] == "GroundEstimate"]
    assert len(estimates) == 1 and 0 <= estimates[0]["ground"] < 4, out
    assert [m["joint"] for m in out if m["type"] == "Command"] == [0, 1, 2, 0, 1, 2]
    assert ctrl.state == 2, "running"
