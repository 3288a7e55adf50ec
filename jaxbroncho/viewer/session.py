"""A hand-driving session: one environment, its episode history, undo, recording, playback.

Everything the viewer does to the simulation lives here, with no browser and
no viser, so that it is tested without either (``tests/viewer``). The
episode is a list of env states, one per step taken plus the reset, and a
cursor into it: an action steps from the state at the cursor (dropping any
states after it, so that driving on from a point of a playback branches
there), undo moves the cursor back one step and drops what followed, and
playback loads a recording's reset key and actions and replays them.

The env's reset and step are jitted once each, with the task table as an
argument (``BronchoEnv.replace``), so that choosing another task does not
compile the step again (unless the table changes size, as for ``random``).
It reads only the stable parts of the env state: ``pipeline_state.robot``,
``.k``, ``.steps``, ``.task``, ``metrics`` and the observation's
``pixels/frames`` and ``proprio``.
"""

from __future__ import annotations

import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho import physics
from jaxbroncho.env import EXIT_NAMES, BronchoEnv
from jaxbroncho.env.tasks import concat_tables, target_branches, task_table
from jaxbroncho.viewer.recording import Recording, RecordingError, env_meta, mismatch


class EpisodeOver(ValueError):
    """An action after the episode ended (success or an exit): reset or undo first."""


@dataclasses.dataclass(frozen=True)
class View:
    """What the viewer draws of one state (host numpy).

    sheath: (n_sheath + 1, 3) float, m, world: sheath nodes, entry to its tip.
    endo: (n_endo + 1, 3) float, m, world: endoscope nodes beyond the sheath,
      from the sheath tip to the camera.
    tip_rotation: (3, 3) float: camera-to-world rotation at the tip (OpenCV:
      columns image right, image down, optical axis).
    frame: (H, W, 3) uint8: the endoscope camera's latest frame.
    contact_points: (M, 3) float, m, world: the contact samples (element
      midpoints and distal nodes, base to tip).
    contact_force: (M,) float, N: the wall force at each sample.
    target: (3,) float, m, world: the task's target.
    metrics: the paper's metrics and the step's: ``generation`` (branch k on
      the path), ``distance`` (tip to target, m), ``steps``, ``f_max``
      (episode's largest contact force, N), ``force`` (this step's largest,
      N), ``reward``, ``exit`` (``EXIT_NAMES``), ``success`` (bool),
      ``converged`` (bool).
    """

    sheath: np.ndarray
    endo: np.ndarray
    tip_rotation: np.ndarray
    frame: np.ndarray
    contact_points: np.ndarray
    contact_force: np.ndarray
    target: np.ndarray
    metrics: dict

    @property
    def tip(self) -> np.ndarray:
        """(3,) float, m, world: the camera's position."""
        return self.endo[-1]


def seed_key(seed: int) -> np.ndarray:
    """(2,) uint32: the reset key of episode ``seed`` (``rollout.reset_keys(seed, 1)[0]``,
    so that a hand-driven episode and trial 0 of a rollout with that seed start alike)."""
    from jaxbroncho.env.rollout import reset_keys

    return np.asarray(reset_keys(seed, 1)[0], np.uint32)


def task_rows(env: BronchoEnv, task: str):
    """The ``TaskTable`` of ``task`` in ``env``'s anatomies; ``ValueError`` (one line) for
    a task the config or the tree cannot give."""
    cfg = env.config.replace(task=task)  # EnvConfig checks the name
    return concat_tables([
        task_table(a, target_branches(a, cfg), shift, k)
        for k, (a, shift) in enumerate(zip(env.airways, env.shifts, strict=True))
    ])


class Session:
    """One environment driven step by step.

    Args:
      env: the environment (``BronchoEnv``).
      seed: the first episode's seed (``seed_key``); each ``reset()`` without
        a seed takes the next one.
      task: the first task (default ``env.config.task``).

    Thread-safe: viser calls its handlers from a thread pool, so every method
    that changes the episode holds ``lock`` (re-entrant; a caller may hold it
    around a check and a change).
    """

    def __init__(self, env: BronchoEnv, seed: int = 0, task: str | None = None):
        self.env = env
        self.lock = threading.RLock()

        def reset(tasks, key):
            return env.replace(tasks=tasks).reset(key)

        def step(tasks, state, action):
            return env.replace(tasks=tasks).step(state, action)

        self._reset = jax.jit(reset)
        self._step = jax.jit(step)
        self.task = env.config.task
        self.tasks = env.tasks
        if task is not None and task != self.task:
            self.tasks, self.task = task_rows(env, task), task
        self._host_tasks()
        self.seed = seed
        self.source = "hand"
        self.replay_error: float | None = None
        self.reset(seed)

    def warm(self) -> None:
        """Compile the step now (one step from the reset, thrown away), so that the
        first action a person takes answers as fast as the rest."""
        jax.block_until_ready(self._step(self.tasks, self.states[0], jnp.asarray(0, jnp.int32)))

    # -- episode -----------------------------------------------------------------
    @property
    def state(self):
        """The env ``State`` at the cursor."""
        return self.states[self.cursor]

    @property
    def done(self) -> bool:
        return bool(self.state.done > 0)

    def reset(self, seed: int | None = None, key: np.ndarray | None = None) -> None:
        """A new episode: from ``key`` (2,) uint32, else from ``seed`` (default: the
        next seed after the current one)."""
        with self.lock:
            if key is None:
                if seed is None:
                    seed = self.seed + 1
                if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
                    raise ValueError(f"seed must be an int >= 0, got {seed!r}")
                self.seed = int(seed)
                key = seed_key(self.seed)
            self.key = np.asarray(key, np.uint32)
            self.states = [self._reset(self.tasks, jnp.asarray(self.key))]
            self.actions: list[int] = []
            self.cursor = 0
            self.source = "hand"
            self.replay_error = None

    def act(self, action) -> None:
        """Take one of the 12 actions (``physics.ACTION_NAMES``) from the state at the
        cursor. ``ValueError`` for anything but an int in [0, 12); ``EpisodeOver``
        once the episode has ended."""
        physics.check_action(action)
        with self.lock:
            if self.done:
                raise EpisodeOver(f"the episode has ended ({self.exit_name}): reset or undo")
            nxt = self._step(self.tasks, self.state, jnp.asarray(action, jnp.int32))
            del self.states[self.cursor + 1:], self.actions[self.cursor:]
            self.states.append(nxt)
            self.actions.append(int(action))
            self.cursor += 1

    def undo(self) -> None:
        """Go back one step and forget the steps after it; ``ValueError`` at the reset."""
        with self.lock:
            if self.cursor == 0:
                raise ValueError("nothing to undo: this is the episode's start")
            self.cursor -= 1
            del self.states[self.cursor + 1:], self.actions[self.cursor:]

    def seek(self, index: int) -> None:
        """Show the state after ``index`` steps (playback); later steps are kept."""
        with self.lock:
            if isinstance(index, bool) or not isinstance(index, int | np.integer) or not (
                    0 <= index < len(self.states)):
                raise ValueError(f"step {index!r} is not in [0, {len(self.states) - 1}]")
            self.cursor = int(index)

    def set_task(self, task: str) -> None:
        """Switch to another task (``UL5``, ``LOBE:GEN[:RULE]``, ...) and reset with the same
        seed. ``ValueError`` (one line) for a task that cannot be had; nothing changes then."""
        if not isinstance(task, str) or not task.strip():
            raise ValueError(f"task must be a name such as UL5 or LUL:4, got {task!r}")
        task = task.strip()
        tasks = task_rows(self.env, task)
        with self.lock:
            self.tasks, self.task = tasks, task
            self._host_tasks()
            self.reset(self.seed)

    def _host_tasks(self) -> None:
        # Host copies of what every redraw reads (indexing device arrays costs a dispatch).
        self.targets = np.asarray(self.tasks.target, np.float64)  # (T, 3) m
        self.path_branches = np.asarray(self.tasks.num)  # (T,) branches on each path

    @property
    def exit_name(self) -> str:
        return EXIT_NAMES[int(self.state.metrics["episode/exit_reason"])]

    # -- drawing -------------------------------------------------------------------
    def view(self, state=None) -> View:
        """The ``View`` of ``state`` (default: the state at the cursor)."""
        state = self.state if state is None else state
        es = state.pipeline_state
        robot = es.robot
        nodes = np.asarray(robot.nodes, np.float64)
        ns = self.env.model.n_sheath
        mids = 0.5 * (nodes[:-1] + nodes[1:])
        samples = np.stack([mids, nodes[1:]], axis=1).reshape(-1, 3)
        row = int(es.task)
        target = self.targets[row]
        m = {k: float(v) for k, v in jax.device_get(state.metrics).items()}
        reason = int(m["episode/exit_reason"])
        metrics = {
            "generation": int(es.k),
            "distance": float(np.linalg.norm(nodes[-1] - target)),
            "steps": int(es.steps),
            "f_max": m["episode/f_max"],
            "force": m["step/force_max"],
            "reward": float(state.reward),
            "exit": EXIT_NAMES[reason],
            "success": m["episode/success"] > 0,
            "converged": m["step/converged"] > 0 or int(es.steps) == 0,
        }
        return View(
            sheath=nodes[: ns + 1], endo=nodes[ns:],
            tip_rotation=np.asarray(robot.tip_frame, np.float64),
            frame=np.asarray(state.obs["pixels/frames"][-1]),
            contact_points=samples, contact_force=np.asarray(robot.contact_force, np.float64),
            target=target, metrics=metrics,
        )

    # -- recording and playback ------------------------------------------------------
    def recording(self) -> Recording:
        """The episode up to the cursor as a ``Recording`` (Stage I format)."""
        with self.lock:
            states = self.states[: self.cursor + 1]
            actions = self.actions[: self.cursor]
        n = len(actions)
        obs = [s.obs for s in states]
        img = np.asarray(obs[0]["pixels/frames"]).shape
        frames = np.stack([np.asarray(o["pixels/frames"]) for o in obs[:-1]]) if n else \
            np.zeros((0, *img), np.uint8)
        nxt = np.stack([np.asarray(o["pixels/frames"][-1]) for o in obs[1:]]) if n else \
            np.zeros((0, *img[1:]), np.uint8)
        p = np.asarray(obs[0]["proprio"]).shape
        proprio = np.stack([np.asarray(o["proprio"]) for o in obs[:-1]]).astype(np.float32) \
            if n else np.zeros((0, *p), np.float32)
        last = states[-1]
        meta = {**env_meta(self.env), "task": self.task, "seed": self.seed,
                "source": self.source,
                "exit": EXIT_NAMES[int(last.metrics["episode/exit_reason"])]}
        return Recording(
            frames=frames, next_frame=nxt, proprio=proprio,
            actions=np.asarray(actions, np.int32),
            backbone=np.stack([np.asarray(s.pipeline_state.robot.nodes) for s in states]
                              ).astype(np.float32),
            reward=np.asarray([float(s.reward) for s in states[1:]], np.float32),
            reset_key=self.key.copy(), meta=meta,
        )

    def play(self, rec: Recording, name: str = "recording") -> None:
        """Load ``rec`` for playback: its task and reset key, then its actions replayed;
        the cursor is left at the start. ``RecordingError`` if it was made with other
        settings or does not replay (its episode ends before its last action)."""
        why = mismatch(rec.meta, self.env)
        if why:
            raise RecordingError(f"{name}: {why}")
        with self.lock:
            task, tasks = self.task, self.tasks
            if rec.meta["task"] != self.task:
                try:
                    tasks, task = task_rows(self.env, rec.meta["task"]), rec.meta["task"]
                except ValueError as err:
                    raise RecordingError(f"{name}: task {rec.meta['task']!r}: {err}") from None
            states = [self._reset(tasks, jnp.asarray(rec.reset_key))]
            for i, a in enumerate(rec.actions.tolist()):
                if states[-1].done > 0:
                    raise RecordingError(f"{name}: the episode ends at step {i} of {rec.size}, "
                                         "before its last action")
                states.append(self._step(tasks, states[-1], jnp.asarray(a, jnp.int32)))
            nodes = np.stack([np.asarray(s.pipeline_state.robot.nodes) for s in states])
            self.tasks, self.task = tasks, task
            self._host_tasks()
            self.key = rec.reset_key.astype(np.uint32)
            self.seed = int(rec.meta.get("seed", self.seed))
            self.states, self.actions, self.cursor = states, rec.actions.tolist(), 0
            self.source = str(rec.meta.get("source", "hand"))
            self.replay_error = float(np.max(np.abs(nodes - rec.backbone)))
