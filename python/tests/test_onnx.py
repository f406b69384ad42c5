"""The ONNX export under onnxruntime against the runtime's forward pass: every method's
committed blob on 1,000 recorded observations of each training task, and a version-2 blob
with the paper's FeatureUpdate MLP."""

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

import strider

ROOT = Path(__file__).resolve().parents[2]
RUNS = ROOT / "docs/results/multitask/runs"
TRAIN_TASKS = [f"hopper-{i:02d}:{['ice', 'snow', 'grass', 'concrete'][i % 4]}" for i in range(20)]


def recorded(policy, task, n=1000, seed=3):
    """`n` observations of the policy's own episodes on `task`."""
    env = strider.make(task)
    obs, _ = env.reset(seed=seed)
    out = []
    while len(out) < n:
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(policy.act(obs, task))
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(out)


def rows(policy, task):
    robot, ground = task.split(":")
    m = policy.manifest
    r = m["robots"].index(robot) if policy.manifest["robot_embed"] else 0
    g = m["grounds"].index(ground) if policy.manifest["env_embed"] else 0
    return r, g


@pytest.mark.parametrize("method", ["gnn-embedding", "mlp-embedding", "mlp", "hcp-i"])
def test_onnx_matches_the_runtime_on_recorded_observations(tmp_path, method):
    policy = strider.Policy(RUNS / f"{method}-s1/policy.blob")
    path = tmp_path / "policy.onnx"
    strider.export_onnx(policy, str(path))
    onnx.checker.check_model(onnx.load(str(path)))
    model = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for task in TRAIN_TASKS:
        obs = recorded(policy, task)
        want = np.stack([policy.act(o, task) for o in obs])
        r, g = rows(policy, task)
        got = model.run(
            None,
            {
                "obs": obs.astype(np.float32),
                "robot": np.full(len(obs), r, dtype=np.int64),
                "ground": np.full(len(obs), g, dtype=np.int64),
            },
        )[0]
        worst = max(worst, float(np.abs(got - want).max()))
    assert worst < 1e-5, f"{method}: max |onnx − runtime| = {worst}"


def test_onnx_of_a_feature_mlp_blob(tmp_path):
    blob = ROOT / "runtime/tests/data/golden-gnn-feature-mlp.blob"
    policy = strider.Policy(blob)
    assert policy.manifest["update_layers"] == 2 and policy.manifest["format_version"] == 2
    path = tmp_path / "policy.onnx"
    strider.export_onnx(blob, str(path))
    model = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    obs = rng.uniform(-3, 3, size=(500, policy.manifest["obs_dim"]))
    robots = rng.integers(0, len(policy.manifest["robots"]), size=500)
    grounds = rng.integers(0, len(policy.manifest["grounds"]), size=500)
    want = np.stack([
        policy.act(o, f"{policy.manifest['robots'][r]}:{policy.manifest['grounds'][g]}")
        for o, r, g in zip(obs, robots, grounds)
    ])
    got = model.run(None, {"obs": obs.astype(np.float32), "robot": robots, "ground": grounds})[0]
    assert np.abs(got - want).max() < 1e-5
