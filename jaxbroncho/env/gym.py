"""A Gymnasium ``VectorEnv`` over the vmapped, jitted environment.

For users of other RL libraries: numpy in, numpy out, same-step auto-reset
(a finished sub-environment restarts at once with a new draw; its last
observation is in ``infos['final_obs']`` and the mask ``infos['_final_obs']``).
Needs the optional dependency ``gymnasium`` (``pip install jaxbroncho[gym]``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho import physics
from jaxbroncho.env.bronchoscopy import NUM_ACTIONS, BronchoEnv
from jaxbroncho.env.wrappers import ResampleAutoReset

try:
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode, VectorEnv
except ImportError as err:  # pragma: no cover - exercised only without gymnasium
    raise ImportError("jaxbroncho.env.gym needs gymnasium: pip install 'jaxbroncho[gym]'") from err


class BronchoVectorEnv(VectorEnv):
    """``num_envs`` copies of a ``BronchoEnv`` stepped together under one jit.

    Observation: Dict(frames: Box(0, 255, (3, H, W, 3), uint8), proprio:
    Box(-inf, inf, (3 n,), float32), action_mask: MultiBinary(12), 1 where
    the action is not spent at a limit; actuation: Box(-1, 1, (6,), float32),
    the actuation scaled onto its limits); action: Discrete(12) per sub-env.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: BronchoEnv, num_envs: int, seed: int = 0):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.env = env
        self.num_envs = num_envs
        shapes = env.observation_size
        self.single_observation_space = gym.spaces.Dict(
            {
                "frames": gym.spaces.Box(0, 255, shapes["pixels/frames"], np.uint8),
                "proprio": gym.spaces.Box(-np.inf, np.inf, shapes["proprio"], np.float32),
                "action_mask": gym.spaces.MultiBinary(NUM_ACTIONS),
                "actuation": gym.spaces.Box(-1.0, 1.0, shapes["actuation"], np.float32),
            }
        )
        self.single_action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        wrapped = ResampleAutoReset(env)
        self._reset = jax.jit(wrapped.reset)
        self._step = jax.jit(wrapped.step)
        self._key = jax.random.PRNGKey(seed)
        self._state = None

    @staticmethod
    def _np_obs(obs) -> dict:
        return {
            "frames": np.asarray(obs["pixels/frames"]),
            "proprio": np.asarray(obs["proprio"], np.float32),
            "action_mask": np.asarray(obs["action_mask"], np.int8),
            "actuation": np.asarray(obs["actuation"], np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        del options
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, k = jax.random.split(self._key)
        self._state = self._reset(jax.random.split(k, self.num_envs))
        return self._np_obs(self._state.obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(
                f"actions must be {self.num_envs} integers, got shape {a.shape} dtype {a.dtype}"
            )
        physics.check_actions(a)
        self._state = self._step(self._state, jnp.asarray(a, jnp.int32))
        s = self._state
        done = np.asarray(s.done) > 0
        trunc = (np.asarray(s.info["truncation"]) > 0) & done
        infos = {
            "final_obs": self._np_obs(s.info["final_obs"]),
            "_final_obs": done,
            "metrics": {k: np.asarray(v) for k, v in s.info["final_metrics"].items()},
        }
        return (self._np_obs(s.obs), np.asarray(s.reward, np.float32), done & ~trunc, trunc, infos)
