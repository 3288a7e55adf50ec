"""A toy corridor with the bronchoscopy env's interface (frames + proprio observations,
12 actions, ``episode/success`` metrics, truncation), for tests of the learning machinery
(PPO, DQNN) that must not wait for the real env's compilation."""

import jax.numpy as jnp
from brax.envs.base import Env, State

GOAL, LIMIT, SIZE, N_BACKBONE = 4, 16, 16, 8


class Corridor(Env):
    """Action 0 steps forward, 1 back, the other ten do nothing; the goal is 4 steps away.

    Reward: the progress (+-1) and +10 on reaching the goal. Episodes are cut
    (truncated) after 16 steps. The frame shows the position as a bright column.
    """

    def _obs(self, x):
        col = (jnp.arange(SIZE) == 2 * x + 2).astype(jnp.uint8) * 255
        frame = jnp.broadcast_to(col[None, :, None], (SIZE, SIZE, 3))
        return {"pixels/frames": jnp.stack([frame] * 3),
                "proprio": jnp.full((3 * N_BACKBONE,), x / GOAL, jnp.float32)}

    def _metrics(self, x, t):
        return {"episode/success": (x >= GOAL).astype(jnp.float32),
                "episode/actions": t.astype(jnp.float32)}

    def reset(self, rng):
        x = jnp.zeros((), jnp.int32)
        ps = {"x": x, "t": jnp.zeros((), jnp.int32)}
        z = jnp.zeros(())
        return State(pipeline_state=ps, obs=self._obs(x), reward=z, done=z,
                     metrics=self._metrics(x, ps["t"]), info={"truncation": z})

    def step(self, state, action):
        x, t = state.pipeline_state["x"], state.pipeline_state["t"] + 1
        nx = jnp.clip(x + jnp.where(action == 0, 1, jnp.where(action == 1, -1, 0)), 0, GOAL)
        success = nx >= GOAL
        timeout = (t >= LIMIT) & ~success
        reward = (nx - x).astype(jnp.float32) + 10.0 * success
        info = dict(state.info, truncation=timeout.astype(jnp.float32))
        return state.replace(pipeline_state={"x": nx, "t": t}, obs=self._obs(nx), reward=reward,
                             done=(success | timeout).astype(jnp.float32),
                             metrics=self._metrics(nx, t), info=info)

    @property
    def observation_size(self):
        return {"pixels/frames": (3, SIZE, SIZE, 3), "proprio": (3 * N_BACKBONE,)}

    @property
    def action_size(self):
        return 12

    @property
    def backend(self):
        return "toy"
