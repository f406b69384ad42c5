"""The Python package against Gymnasium's checker and against strider's own command line:
the same episodes, the same actions, the runtime's errors as Python exceptions."""

import functools
import json
import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import strider

ROOT = Path(__file__).resolve().parents[2]
BLOB = ROOT / "docs/results/multitask/runs/gnn-embedding-s1/policy.blob"
MLP_BLOB = ROOT / "docs/results/multitask/runs/mlp-s1/policy.blob"

# What Gymnasium's checker says of every environment with unbounded observations (its own
# MuJoCo Hopper-v5 included) and of one not made through gymnasium.make.
KNOWN_WARNINGS = (
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
    "Not able to test alternative render modes",
)


@functools.lru_cache(maxsize=None)
def strider_bin() -> Path:
    """The `strider` binary: $STRIDER_BIN, or the release build (built if missing)."""
    if os.environ.get("STRIDER_BIN"):
        return Path(os.environ["STRIDER_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    exe = target / "release" / "strider"
    if not exe.exists():
        subprocess.run(["cargo", "build", "--release", "-p", "strider"], cwd=ROOT, check=True)
    return exe


def test_env_checker_passes_with_only_the_known_warnings():
    env = strider.make("hopper-03:concrete")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(k in str(w.message) for k in KNOWN_WARNINGS)]
    assert unexpected == []
    assert env.observation_space.shape == (11,)
    assert env.observation_space.dtype == np.float64
    assert env.action_space.shape == (3,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


def test_seeding_is_gymnasiums():
    env = strider.make("hopper-00:ice")
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    d, _ = env.reset()
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(c, d)


def run_episode(policy, task, seed):
    env = strider.make(task)
    obs, _ = env.reset(seed=seed)
    total, steps, terms = 0.0, 0, {"reward_forward": 0.0, "reward_ctrl": 0.0, "reward_survive": 0.0}
    while True:
        obs, r, terminated, truncated, info = env.step(policy.act(obs, task))
        total += r
        steps += 1
        for k in terms:
            terms[k] += info[k]
        if terminated or truncated:
            return total, steps, terms


@pytest.mark.parametrize("blob", [BLOB, MLP_BLOB], ids=["gnn-embedding", "mlp"])
def test_episodes_match_strider_eval_exactly(blob):
    tasks = ["hopper-03:concrete", "hopper-06:grass"]
    out = subprocess.run(
        [str(strider_bin()), "eval", "--policy", str(blob), "--tasks", ",".join(tasks),
         "--episodes", "2", "--json"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    v = json.loads(out)
    evals = {t["task"]: t for t in (v["tasks"] if isinstance(v, dict) else v)}
    policy = strider.Policy(blob)
    for task in tasks:
        runs = [run_episode(policy, task, strider.EVAL_SEED + k) for k in range(2)]
        returns = [r[0] for r in runs]
        assert np.mean(returns) == evals[task]["mean_return"], task
        assert np.mean([r[1] for r in runs]) == evals[task]["mean_length"], task
        total, _, terms = runs[0]
        assert abs(sum(terms.values()) - total) < 1e-9


def test_vector_env_steps_as_single_envs_and_autoresets_next_step():
    tasks = ["hopper-00:ice", "hopper-01:snow", "hopper-02:grass"]
    vec = strider.make_vec(tasks, 3)
    assert vec.tasks == tasks
    obs, _ = vec.reset(seed=40)
    singles = [strider.make(t) for t in tasks]
    single_obs = [e.reset(seed=40 + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(obs, np.stack(single_obs))
    rng = np.random.default_rng(0)
    done_once = np.zeros(3, dtype=bool)
    pending = np.zeros(3, dtype=bool)
    for _ in range(400):
        actions = rng.uniform(-1, 1, size=(3, 3)).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(actions)
        for i, e in enumerate(singles):
            if pending[i]:
                # The step after an episode's end resets that world, reward 0.
                o, _ = e.reset()
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                assert not info["_reward_forward"][i]
            else:
                o, r, te, tr, inf = e.step(actions[i])
                assert rew[i] == r and term[i] == te and trunc[i] == tr
                assert info["reward_forward"][i] == inf["reward_forward"]
            assert np.array_equal(obs[i], o)
        pending = term | trunc
        done_once |= pending
    assert done_once.any(), "no episode ended in 400 random steps"


def test_vector_env_autoresets_in_the_same_step_when_asked():
    from gymnasium.vector import AutoresetMode

    tasks = ["hopper-00:ice", "hopper-02:grass"]
    vec = strider.make_vec(tasks, 2, autoreset_mode=AutoresetMode.SAME_STEP)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = vec.reset(seed=7)
    singles = [strider.make(t) for t in tasks]
    for i, e in enumerate(singles):
        e.reset(seed=7 + i)
    rng = np.random.default_rng(1)
    ended = 0
    for _ in range(300):
        actions = rng.uniform(-1, 1, size=(2, 3)).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(actions)
        for i, e in enumerate(singles):
            o, r, te, tr, _ = e.step(actions[i])
            assert rew[i] == r and term[i] == te and trunc[i] == tr
            if te or tr:
                # The last observation in info, the new episode's in obs, in one step.
                assert info["_final_obs"][i] and np.array_equal(info["final_obs"][i], o)
                o, _ = e.reset()
                ended += 1
            elif "_final_obs" in info:
                assert not info["_final_obs"][i] and info["final_obs"][i] is None
            assert np.array_equal(obs[i], o)
    assert ended > 0, "no episode ended in 300 random steps"
    with pytest.raises(ValueError, match="NEXT_STEP or SAME_STEP"):
        strider.make_vec(tasks, 2, autoreset_mode=AutoresetMode.DISABLED)


def test_policy_exposes_its_manifest_and_tensors():
    p = strider.Policy(BLOB)
    m = p.manifest
    assert m["method"] == "gnn-embedding" and m["format_version"] == 1
    assert len(m["robots"]) == 20 and m["grounds"][:4] == ["ice", "snow", "grass", "concrete"]
    assert p.tensors["RobotEmbedding"].shape == (20, m["robot_embed"])
    assert p.tensors["RoundWeight(0)"].shape == (m["hidden"], 10)
    assert p.tensors["ObsMean"].shape == (1, 11)
    a = p.act(np.zeros(11), "hopper-00:concrete")
    assert a.dtype == np.float32 and a.shape == (3,)


def test_bad_input_raises_with_the_runtimes_messages(tmp_path):
    env = strider.make("hopper-00:concrete")
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action has 2 components, the robot has 3 joints"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="hopper-99"):
        strider.make("hopper-99:concrete")
    with pytest.raises(ValueError, match="ROBOT:GROUND"):
        strider.make("concrete")
    with pytest.raises(OSError, match="cannot read"):
        strider.Policy(tmp_path / "missing.blob")
    bad = tmp_path / "bad.blob"
    b = bytearray(BLOB.read_bytes())
    b[60] ^= 1
    bad.write_bytes(bytes(b))
    with pytest.raises(ValueError, match="CRC"):
        strider.Policy(bad)
    p = strider.Policy(BLOB)
    with pytest.raises(ValueError, match="observation has 10 values, the policy takes 11"):
        p.act(np.zeros(10), "hopper-00:concrete")
    with pytest.raises(ValueError, match="not in the policy's table"):
        p.act(np.zeros(11), "walker-00:concrete")
    with pytest.raises(ValueError, match="not finite"):
        p.act(np.full(11, np.inf), "hopper-00:concrete")
    with pytest.raises(ValueError, match="num_envs"):
        strider.make_vec("train", 0)
