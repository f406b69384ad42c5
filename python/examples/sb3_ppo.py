"""Stable-Baselines3 PPO on strider's Hopper-v5 (``strider.make_vec``) against the same PPO
on Gymnasium's MuJoCo Hopper-v5, and both against ``strider train`` — the same
hyper-parameters (CleanRL's ``ppo_continuous_action``: 8 worlds × 256 steps, 32 minibatches,
10 epochs, lr 3e-4, observation and reward normalisation, a 64×64 tanh MLP), the same budget,
the same deterministic evaluation (10 episodes seeded ``strider.EVAL_SEED + k``), one after
another in one run on one machine.

Not part of the tests (it trains for minutes per run). Needs ``stable-baselines3``,
``gymnasium[mujoco]`` and the ``strider`` binary (``--strider``, default the release build):

    python python/examples/sb3_ppo.py --steps 1000000 --seeds 1 2 3 --out sb3.json

Prints one line per run and writes every run's figures to ``--out`` (JSON) as it goes; run
again with the same ``--out`` to continue an interrupted comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

import strider

TASK = "hopper-00:concrete"  # the unmodified Hopper on MuJoCo's floor
NUM_ENVS = 8
EVAL_EPISODES = 10
ROOT = Path(__file__).resolve().parents[2]


def strider_sb3_env(num_envs: int):
    """``strider.make_vec`` as a Stable-Baselines3 vector environment (SB3 resets a world in
    the step that ended its episode: Gymnasium's SAME_STEP mode)."""
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class StriderVecEnv(VecEnv):
        def __init__(self):
            self.vec = strider.make_vec(TASK, num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
            super().__init__(num_envs, self.vec.single_observation_space, self.vec.single_action_space)
            self._actions = None

        def reset(self):
            seeds = [s for s in self._seeds] if getattr(self, "_seeds", None) else None
            obs, _ = self.vec.reset(seed=seeds if seeds and seeds[0] is not None else None)
            self._reset_seeds()
            return obs.astype(np.float32)

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            obs, rew, term, trunc, info = self.vec.step(self._actions)
            dones = term | trunc
            infos = [{} for _ in range(num_envs)]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = info["final_obs"][i].astype(np.float32)
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            return obs.astype(np.float32), rew.astype(np.float32), dones, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.vec, attr_name, None)] * num_envs

        def set_attr(self, attr_name, value, indices=None):
            pass

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [None] * num_envs

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * num_envs

    return StriderVecEnv()


def mujoco_sb3_env(num_envs: int):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env("Hopper-v5", n_envs=num_envs)


def sb3_run(sim: str, seed: int, steps: int) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    torch.manual_seed(seed)
    raw = strider_sb3_env(NUM_ENVS) if sim == "strider" else mujoco_sb3_env(NUM_ENVS)
    raw.seed(seed)
    env = VecNormalize(VecMonitor(raw), norm_obs=True, norm_reward=True, gamma=0.99)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=256,
        batch_size=NUM_ENVS * 256 // 32,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    env.training = False

    def act(obs: np.ndarray) -> np.ndarray:
        o = env.normalize_obs(obs.astype(np.float32)[None, :])
        a, _ = model.predict(o, deterministic=True)
        return np.clip(a[0], -1.0, 1.0)

    returns = evaluate(sim, act)
    return {"method": f"sb3-ppo on {sim}", "sim": sim, "seed": seed, "env_steps": steps,
            "wall_s": wall, "env_steps_per_s": steps / wall, **returns}


def evaluate(sim: str, act) -> dict:
    """Mean and std of the deterministic return over EVAL_EPISODES episodes."""
    env = strider.make(TASK) if sim == "strider" else gym.make("Hopper-v5")
    returns, lengths = [], []
    for k in range(EVAL_EPISODES):
        obs, _ = env.reset(seed=strider.EVAL_SEED + k)
        total, n, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total, n, done = total + r, n + 1, term or trunc
        returns.append(total)
        lengths.append(n)
    return {"mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "mean_length": float(np.mean(lengths))}


def env_speed(sim: str, steps: int) -> dict:
    """Env-steps/s of the vector environment alone (8 worlds, uniform random actions), as SB3
    steps it: strider.make_vec against Gymnasium's synchronous MuJoCo Hopper-v5."""
    if sim == "strider":
        vec = strider.make_vec(TASK, NUM_ENVS, autoreset_mode=AutoresetMode.SAME_STEP)
    else:
        vec = gym.make_vec("Hopper-v5", num_envs=NUM_ENVS, vectorization_mode="sync",
                           vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps // NUM_ENVS, NUM_ENVS, 3)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        vec.step(a)
    wall = time.perf_counter() - t0
    vec.close()
    return {"sim": sim, "env_steps": len(actions) * NUM_ENVS, "wall_s": wall,
            "env_steps_per_s": len(actions) * NUM_ENVS / wall}


def strider_run(exe: Path, seed: int, steps: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([str(exe), "train", "--config", "configs/hopper-mlp.toml", "--seed", str(seed),
                        "--steps", str(steps), "--out", d, "--quiet"], cwd=ROOT, check=True)
        wall = time.perf_counter() - t0
        out = subprocess.run([str(exe), "eval", "--policy", f"{d}/policy.blob", "--tasks", TASK,
                              "--episodes", str(EVAL_EPISODES), "--json"],
                             cwd=ROOT, check=True, capture_output=True, text=True).stdout
    e = json.loads(out)[0]
    return {"method": "strider train", "sim": "strider", "seed": seed, "env_steps": steps,
            "wall_s": wall, "env_steps_per_s": steps / wall, "mean_return": e["mean_return"],
            "std_return": e["std_return"], "mean_length": e["mean_length"]}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} logical CPUs)"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1, help="torch and strider threads")
    default_exe = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "strider"
    ap.add_argument("--strider", type=Path, default=default_exe)
    ap.add_argument("--env-only", type=int, default=0, metavar="STEPS",
                    help="instead of training, time each vector environment alone for STEPS env steps")
    a = ap.parse_args()
    if a.env_only:
        speeds = [env_speed(sim, a.env_only) for sim in ("strider", "mujoco")]
        for r in speeds:
            print(f"{r['sim']:<8} vector env alone: {r['env_steps_per_s']:>9.0f} env-steps/s", flush=True)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"meta": {"date": time.strftime("%Y-%m-%d"), "cpu": cpu_name(),
                                            "task": TASK, "num_envs": NUM_ENVS}, "env_only": speeds}, indent=2))
        tmp.replace(a.out)
        return
    import stable_baselines3
    import torch

    torch.set_num_threads(a.threads)
    os.environ["RAYON_NUM_THREADS"] = str(a.threads)
    # Runs already in --out (same budget) are kept, not repeated: an interrupted comparison
    # continues where it stopped.
    runs = json.loads(a.out.read_text())["runs"] if a.out.exists() else []
    done = {(r["method"], r["seed"]) for r in runs if r["env_steps"] == a.steps}
    for seed in a.seeds:
        for method, run in (("sb3-ppo on strider", lambda: sb3_run("strider", seed, a.steps)),
                            ("sb3-ppo on mujoco", lambda: sb3_run("mujoco", seed, a.steps)),
                            ("strider train", lambda: strider_run(a.strider, seed, a.steps))):
            if (method, seed) in done:
                continue
            r = run()
            runs.append(r)
            print(f"{r['method']:<22} seed {seed}: {r['env_steps_per_s']:>8.0f} env-steps/s, "
                  f"return {r['mean_return']:.1f} ± {r['std_return']:.1f}", flush=True)
            meta = {"date": time.strftime("%Y-%m-%d"), "cpu": cpu_name(),
                    "threads": a.threads, "stable_baselines3": stable_baselines3.__version__,
                    "torch": torch.__version__, "gymnasium": gym.__version__,
                    "mujoco": __import__("mujoco").__version__, "task": TASK, "eval_episodes": EVAL_EPISODES}
            tmp = a.out.with_suffix(".tmp")
            tmp.write_text(json.dumps({"meta": meta, "runs": runs}, indent=2))
            tmp.replace(a.out)


if __name__ == "__main__":
    main()
