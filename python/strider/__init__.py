"""strider from Python: Gymnasium environments on strider's simulator and policy blobs run
through strider's runtime.

- ``strider.make("hopper-00:concrete")`` — a ``gymnasium.Env`` with Hopper-v5's spaces and
  rules on one robot × ground task of the pool; ``info`` carries the reward terms.
- ``strider.make_vec(["train"], num_envs=20)`` — a ``gymnasium.vector.VectorEnv`` whose
  worlds step in Rust on all cores with the GIL released, autoreset in Gymnasium 1.x's
  default next-step mode.
- ``strider.Policy("policy.blob")`` — ``act(obs, task)`` through the runtime's forward pass
  (the controller's f32 arithmetic, bit for bit), the manifest and the tensors as numpy
  arrays.
- ``strider.export_onnx("policy.blob", "policy.onnx")`` — the deployable policy as a
  standard ONNX model (needs the ``onnx`` package).
- ``strider.encode_can(msg)`` / ``strider.decode_can(can_id, data)`` — the bus protocol's
  CAN frames to and from message dicts; ``env.sensor_messages()`` — a robot's sensor frames
  of its current state; ``strider.Controller("policy.blob")`` — the runtime's controller,
  sans-IO, for python-can or any other CAN library to carry.

Seeding follows Gymnasium: ``reset(seed=s)`` seeds the environment's ``np_random`` and its
reset noise; ``reset(seed=strider.EVAL_SEED + k)`` starts exactly the episode ``k`` of
``strider eval``. Errors from the Rust side are ``ValueError`` (bad input) or ``OSError``
(files), with the Rust side's message.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _strider

__all__ = [
    "EVAL_SEED",
    "StriderEnv",
    "VecEnv",
    "Policy",
    "Controller",
    "make",
    "make_vec",
    "export_onnx",
    "encode_can",
    "decode_can",
]

#: Episode ``k`` of ``strider eval`` is the reset seeded ``EVAL_SEED + k``.
EVAL_SEED: int = _strider.EVAL_SEED

_U64 = (1 << 64) - 1


def _observation_space(dim: int) -> spaces.Box:
    return spaces.Box(low=-np.inf, high=np.inf, shape=(dim,), dtype=np.float64)


def _action_space(ranges: Sequence[Sequence[float]]) -> spaces.Box:
    r = np.asarray(ranges, dtype=np.float32)
    return spaces.Box(low=r[:, 0], high=r[:, 1], dtype=np.float32)


class StriderEnv(gym.Env):
    """One robot on one ground with Gymnasium Hopper-v5's observation, reward terms,
    health and termination rules, reset noise and 1000-step limit (truncation)."""

    metadata = {"render_modes": []}

    def __init__(self, task: str, pool: Optional[str] = None):
        self._env = _strider.Env(task, pool)
        self.task = self._env.task
        self.observation_space = _observation_space(self._env.obs_dim)
        self.action_space = _action_space(self._env.ctrl_ranges())
        self._seeded = False

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(int(seed) & _U64)
            self._seeded = True
        elif not self._seeded:
            # Unseeded: draw the reset noise's seed from np_random (OS entropy).
            self._env.seed(int(self.np_random.integers(0, 2**63)))
            self._seeded = True
        obs = np.asarray(self._env.reset(), dtype=np.float64)
        return obs, {}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        obs, reward, terminated, truncated, info = self._env.step(a.tolist())
        return np.asarray(obs, dtype=np.float64), float(reward), terminated, truncated, info

    def sensor_messages(self) -> list[dict]:
        """The sensor messages of the current state, as the robot sends them each control
        period (one ``JointSensor`` per joint, ``BasePose``, ``BaseVelocity``, ``BaseRate``);
        ``encode_can`` turns each into a CAN frame."""
        return self._env.sensor_messages()


class VecEnv(VectorEnv):
    """Many worlds stepped in parallel in Rust. ``tasks`` are selectors (``train``,
    ``unseen`` or ``ROBOT:GROUND``), cycled over the ``num_envs`` worlds. World ``i`` of
    ``reset(seed=s)`` is seeded ``s + i`` (as Gymnasium's ``SyncVectorEnv``).

    ``autoreset_mode`` is Gymnasium's: ``NEXT_STEP`` (the default: the step after an
    episode's end resets that world and ignores its action) or ``SAME_STEP`` (the world is
    reset in the step that ended its episode; the returned observation is the new
    episode's, the last one is in ``info["final_obs"]`` where ``info["_final_obs"]``; the
    form Stable-Baselines3's vector environments use)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        tasks: Union[str, Sequence[str]],
        num_envs: int,
        pool: Optional[str] = None,
        autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP,
    ):
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode {mode}: strider's VecEnv does NEXT_STEP or SAME_STEP")
        self.metadata = {"autoreset_mode": mode}
        if isinstance(tasks, str):
            tasks = [tasks]
        self._batch = _strider.Batch(list(tasks), int(num_envs), pool)
        self.num_envs = int(num_envs)
        self.tasks = self._batch.tasks
        self.single_observation_space = _observation_space(self._batch.obs_dim)
        self.single_action_space = _action_space(self._batch.ctrl_ranges())
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._seeded = False

    def reset(self, *, seed: Optional[Union[int, Sequence[int]]] = None, options: Optional[dict] = None):
        if isinstance(seed, int):
            seeds: Sequence[Optional[int]] = [seed + i for i in range(self.num_envs)]
        elif seed is None:
            seeds = [None] * self.num_envs
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} worlds")
        super().reset(seed=seeds[0] if isinstance(seed, int) else None)
        obs = np.empty((self.num_envs, self.single_observation_space.shape[0]), dtype=np.float64)
        for i, s in enumerate(seeds):
            if s is not None:
                self._batch.seed(i, int(s) & _U64)
            elif not self._seeded:
                self._batch.seed(i, int(self.np_random.integers(0, 2**63)))
            obs[i] = self._batch.reset(i)
        self._seeded = True
        self._needs_reset[:] = False
        return obs, {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        results = self._batch.step(a.reshape(-1).tolist(), (~self._needs_reset).tolist())
        n = self.num_envs
        obs = np.empty((n, self.single_observation_space.shape[0]), dtype=np.float64)
        rewards = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        terms = np.zeros((n, 5), dtype=np.float64)
        for i, (o, r, te, tr, t) in enumerate(results):
            if self._needs_reset[i]:
                # Next-step autoreset: this step resets the world; its action is ignored.
                obs[i] = self._batch.reset(i)
                continue
            obs[i], rewards[i], terminated[i], truncated[i], terms[i] = o, r, te, tr, t
        stepped = ~self._needs_reset
        info: dict[str, Any] = {}
        for k, key in enumerate(
            ["reward_forward", "reward_ctrl", "reward_survive", "x_velocity", "x_position"]
        ):
            info[key] = terms[:, k]
            info["_" + key] = stepped.copy()
        done = terminated | truncated
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
            final = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = obs[i].copy()
                obs[i] = self._batch.reset(int(i))
            if done.any():
                info["final_obs"] = final
                info["_final_obs"] = done.copy()
        else:
            self._needs_reset = done
        return obs, rewards, terminated, truncated, info


class Policy:
    """A policy blob (checked at load: CRC, every shape, finiteness), run through strider's
    runtime forward pass."""

    def __init__(self, path: str):
        self._p = _strider.Policy(str(path))
        self.manifest: dict = self._p.manifest()
        self.tensors: dict[str, np.ndarray] = {
            role: np.asarray(values, dtype=np.float32).reshape(rows, cols)
            for role, rows, cols, values in self._p.tensors()
        }

    def act(self, obs, task: str) -> np.ndarray:
        """The deterministic action (the Gaussian mean, clamped) for the raw observation
        ``obs`` of ``task`` (``ROBOT:GROUND``), in float32 as on the controller."""
        o = np.asarray(obs, dtype=np.float64).reshape(-1)
        return np.asarray(self._p.act(o.tolist(), task), dtype=np.float32)

    def rows(self, task: str) -> tuple[int, int]:
        """The embedding rows ``(robot, ground)`` of ``task``, as a ``TaskSelect`` carries them."""
        return self._p.rows(task)


#: The runtime's controller, sans-IO on the caller's clock (µs):
#: ``Controller(path, tick="sensor-set", set_wait_us=None, sensor_timeout_us=None,
#: hold_periods=None, extrapolate_held=None, command_repeat=None, safe_damping=0.0,
#: now_us=0)`` (None: the runtime's default); ``on_frame(can_id, data, now_us) -> bool`` (False: not a
#: protocol frame, left alone), ``poll(now_us) -> [(can_id, data), …]`` (everything due:
#: commands, status, heartbeats), ``poll_at() -> int`` (when to poll next), ``state`` (1
#: Ready, 2 Running, 3 SafeStop), ``counters() -> dict``.
Controller = _strider.Controller

#: ``encode_can(msg: dict) -> (can_id, data)``: a message dict (``{"type": "Sync", "cycle":
#: 7}``; field names as in ``runtime/PROTOCOL.md``, ``state`` and ``fault`` as their codes)
#: as its CAN frame.
encode_can = _strider.encode_can

#: ``decode_can(can_id, data) -> dict``: a CAN frame as a message dict; ``ValueError`` with
#: the runtime's reason for a frame that is not the protocol's.
decode_can = _strider.decode_can


def make(task: str, pool: Optional[str] = None) -> StriderEnv:
    """The environment of one task (``ROBOT:GROUND``) of the pool (default: strider's)."""
    return StriderEnv(task, pool)


def make_vec(
    tasks: Union[str, Sequence[str]],
    num_envs: int,
    pool: Optional[str] = None,
    autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP,
) -> VecEnv:
    """``num_envs`` worlds over ``tasks`` (selectors), stepped in parallel in Rust."""
    return VecEnv(tasks, num_envs, pool, autoreset_mode)


def export_onnx(policy: Union[str, "Policy"], path: str, opset: int = 17) -> None:
    """Writes a policy (a ``Policy`` or a blob's path) as an ONNX model: inputs ``obs``
    ``[N, obs_dim]`` float32, ``robot`` and ``ground`` ``[N]`` int64 (embedding rows);
    output ``action`` ``[N, action_dim]``. Needs the ``onnx`` package."""
    from .onnx_export import export_onnx as _export

    _export(policy if isinstance(policy, Policy) else Policy(policy), path, opset)
