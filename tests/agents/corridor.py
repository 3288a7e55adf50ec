"""A toy corridor with the bronchoscopy env's interface (frames + proprio observations,
12 actions, ``episode/success`` metrics, truncation, ``action_mask``, ``path_branch`` and
``restart``), for tests of the learning machinery (PPO, DQNN) that must not wait for
the real env's compilation."""

import jax.numpy as jnp
from brax.envs.base import Env, State

GOAL, LIMIT, SIZE, N_BACKBONE = 4, 16, 16, 8


class Corridor(Env):
    """Action 0 steps forward, 1 back, the other ten do nothing; the goal is ``goal``
    steps away (at most 6: the frame is 16 pixels wide).

    Reward: the progress (+-1) and +10 on reaching the goal. Episodes are cut
    (truncated) after ``limit`` steps. The frame shows the position as a bright
    column; ``action_mask`` marks stepping back from the start as spent (it is
    a clipped no-op there), as the real env marks an action at its limit.
    """

    def __init__(self, goal: int = GOAL, limit: int = LIMIT):
        assert 1 <= goal <= (SIZE - 3) // 2
        self.goal, self.limit = goal, limit

    def _obs(self, x):
        col = (jnp.arange(SIZE) == 2 * x + 2).astype(jnp.uint8) * 255
        frame = jnp.broadcast_to(col[None, :, None], (SIZE, SIZE, 3))
        return {"pixels/frames": jnp.stack([frame] * 3),
                "proprio": jnp.full((3 * N_BACKBONE,), x / self.goal, jnp.float32),
                "action_mask": jnp.arange(12) != jnp.where(x == 0, 1, -1)}

    def _metrics(self, ps):
        return {"episode/success": (ps["x"] >= self.goal).astype(jnp.float32),
                "episode/actions": ps["t"].astype(jnp.float32),
                "episode/restarted": ps["restarted"].astype(jnp.float32)}

    def reset(self, rng):
        x = jnp.zeros((), jnp.int32)
        ps = {"x": x, "t": jnp.zeros((), jnp.int32), "restarted": jnp.zeros((), bool)}
        z = jnp.zeros(())
        return State(pipeline_state=ps, obs=self._obs(x), reward=z, done=z,
                     metrics=self._metrics(ps), info={"truncation": z})

    def step(self, state, action):
        ps = state.pipeline_state
        x, t = ps["x"], ps["t"] + 1
        nx = jnp.clip(x + jnp.where(action == 0, 1, jnp.where(action == 1, -1, 0)), 0, self.goal)
        success = nx >= self.goal
        timeout = (t >= self.limit) & ~success
        reward = (nx - x).astype(jnp.float32) + 10.0 * success
        info = dict(state.info, truncation=timeout.astype(jnp.float32))
        ps = dict(ps, x=nx, t=t)
        return state.replace(pipeline_state=ps, obs=self._obs(nx), reward=reward,
                             done=(success | timeout).astype(jnp.float32),
                             metrics=self._metrics(ps), info=info)

    @property
    def max_path_branches(self):
        return self.goal + 1

    def path_branch(self, state):  # each cell of the corridor a "branch"
        return state.pipeline_state["x"]

    def restart(self, state):
        ps = dict(state.pipeline_state, t=jnp.zeros((), jnp.int32),
                  restarted=jnp.ones((), bool))
        z = jnp.zeros(())
        return state.replace(pipeline_state=ps, reward=z, done=z, metrics=self._metrics(ps),
                             info=dict(state.info, truncation=z))

    @property
    def observation_size(self):
        return {"pixels/frames": (3, SIZE, SIZE, 3), "proprio": (3 * N_BACKBONE,),
                "action_mask": (12,)}

    @property
    def action_size(self):
        return 12

    @property
    def backend(self):
        return "toy"
