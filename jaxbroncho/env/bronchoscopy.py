"""The bronchoscopy environment: a ``brax.envs.base.Env`` for one robot.

POMDP of the paper (section III-B): the observation is the three latest
endoscope frames and the robot's backbone points (and, for a policy that
wants it, which actions are not spent at a limit or blocked against the
wall); the action one of the 12
discrete actuations; the reward Eq. 1-5. One step is a pipeline of stages:

    robot  = physics.apply_action(...)   # actuation command, clipped
    robot  = physics.solve(...)          # quasi-static equilibrium with contact
    frame  = render(...)                 # one new 64x64 frame from the tip
    reward, exit = reward_and_exit(...)  # Eq. 1-5 (+ progress), exits, success

All mutable state lives in ``State.pipeline_state`` (an ``EnvState``), which
is what Brax's ``AutoResetWrapper`` restores, so the env works under Brax's
``VmapWrapper``, ``EpisodeWrapper`` and ``AutoResetWrapper``. Functions are
for one environment; batching is the wrappers' job.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct

from jaxbroncho import physics
from jaxbroncho.airways import Airway, SDFGrid, build_airway, combine_grids
from jaxbroncho.env.config import (
    EXIT_NONE,
    EXIT_NUMERICAL,
    EXIT_SUCCESS,
    EXIT_TIME,
    EnvConfig,
    anatomy_configs,
)
from jaxbroncho.env.reward import (
    aim_misalignment,
    locate,
    remaining_path,
    reward_and_exit,
    safe_norm,
)
from jaxbroncho.env.tasks import TaskTable, concat_tables, target_branches, task_table
from jaxbroncho.physics.actuation import action_delta, clip_actuation
from jaxbroncho.render import CameraConfig, RenderGrid, render, render_grid_from_sdf

NUM_ACTIONS = physics.NUM_ACTIONS
SHEATH_ACTIONS = 6  # actions 0..5 drive the sheath, 6..11 the endoscope
PRIOR_GENERATION = 3  # the convenience prior switches tubes at this generation
# An action that moves the actuation by less than this fraction of its step is
# spent: at a limit (``physics.action_moves``) or blocked against the wall.
BLOCKED_FRACTION = 0.25
# The aim term r_m aims at the path point this far past the tip's projection:
# 4 radii of the current branch, clipped to 5-20 mm (the look-ahead
# explorer's defaults, ``ExplorerConfig.lookahead*``).
AIM_RADII, AIM_MIN, AIM_MAX = 4.0, 5e-3, 20e-3


@struct.dataclass
class EnvState:
    """Everything that changes during an episode (Brax's ``pipeline_state``).

    Attributes:
      robot: the physics state.
      frames: (3, H, W, 3) uint8: I_{t-2}, I_{t-1}, I_t.
      task: () int32: row of the ``TaskTable``.
      k: () int32: current branch on the reference path (its generation).
      steps: () int32: actions taken this episode.
      travel: () float, m: tip path length this episode.
      force_max: () float, N: largest contact force this episode.
      force_sum: () float, N: sum over steps of the per-step largest force.
      reason: () int32: exit reason once done (``config.EXIT_NAMES``).
      stiffness: (2,) float: Young's modulus factors (sheath, endoscope).
      last_action: () int32: the action of the last step, after the prior
        (-1 on reset).
      brightness: () float in [0, 1]: the latest frame's mean intensity
        (``_frame``; kept here so that every state, not only the metrics that
        a caller may drop, holds a second use of the shaded image).
      restarted: () bool: the episode began from another episode's state
        (``BronchoEnv.restart``, a training curriculum), not from a reset.
      blocked: (12,) bool: the actions found blocked since the robot last
        moved: each moved the actuation by less than a quarter of its step
        (it stalled against the wall, ``physics.solve``). From an unchanged
        state the quasi-static step would stall the same way again, so the
        ``action_mask`` leaves them out; the first action that moves the
        robot clears the set (with ``EnvConfig.mask_undo``: leaves only its
        inverse in it). All False on reset.
      visited: (H, 6) float: the last H actuation vectors (``Actuation.vector``)
        the robot moved to, newest last, the current one included; H =
        ``EnvConfig.mask_revisit``. The reset's actuation fills it. With the
        option off, one row that nothing reads (orbax cannot save an empty
        array).
    """

    robot: physics.RobotState
    frames: jax.Array
    task: jax.Array
    k: jax.Array
    steps: jax.Array
    travel: jax.Array
    force_max: jax.Array
    force_sum: jax.Array
    reason: jax.Array
    stiffness: jax.Array
    last_action: jax.Array
    brightness: jax.Array
    restarted: jax.Array
    blocked: jax.Array
    visited: jax.Array


@struct.dataclass
class EnvData:
    """The fixed data an env's reset and step read, as one pytree (as MJX's
    ``Model``): ``BronchoEnv.data``, and ``env.replace(data=...)`` for a copy
    that reads other data of the same structure (a jitted function can take it
    as an argument, so a moved target or another wall compiles nothing again).

    tasks: ``TaskTable`` (paths, targets, entries; metres).
    grid: ``airways.SDFGrid``, the signed distance to the wall (m).
    contact: ``physics.ContactField``, the wall as the contact model reads it.
    field: ``render.RenderGrid``, the renderer's float16 copy of the SDF.
    """

    tasks: TaskTable
    grid: SDFGrid
    contact: physics.ContactField
    field: RenderGrid


class BronchoEnv(Env):
    """Robotic bronchoscopy to a target (see the module docstring).

    Args:
      config: the environment's settings.
      airway: an already built airway (default: ``build_airway(config.case)``);
        with ``config.anatomies > 1`` the other anatomies are grown from its
        config and the next seeds.
      robot: robot settings.
      camera: camera settings (default: ``config.image_size`` square,
        ``config.fov_deg``).
      airways: the anatomies to randomise over, already built (overrides
        ``airway`` and ``config.anatomies``; baked with the same grid
        settings).
      progress: show progress bars on stderr while the airways bake and
        the contact and render fields are built.

    With several anatomies they sit side by side in one grid
    (``airways.combine_grids``): anatomy k's world frame is moved by
    ``shifts[k]``, and each task row carries its anatomy's insertion pose.
    """

    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        airway: Airway | None = None,
        robot: physics.RobotConfig = physics.RobotConfig(),
        camera: CameraConfig | None = None,
        airways: list[Airway] | None = None,
        progress: bool = True,
    ):
        self.config = config
        if airways is None:
            first = airway if airway is not None else build_airway(config.case, progress=progress)
            more = anatomy_configs(first.config, config.anatomies)[1:]
            airways = [first] + [build_airway(c, progress=progress) for c in more]
        if not airways:
            raise ValueError("BronchoEnv needs at least one airway")
        self.airways = list(airways)
        self.airway = self.airways[0]
        self.robot_config = robot
        self.model = physics.make_model(robot)
        self.camera = camera or CameraConfig(
            width=config.image_size, height=config.image_size, fov_deg=config.fov_deg
        )
        self.grid, self.shifts = combine_grids([a.grid for a in self.airways])
        tables = [
            task_table(a, target_branches(a, config), shift, k)
            for k, (a, shift) in enumerate(zip(self.airways, self.shifts, strict=True))
        ]
        self.tasks: TaskTable = concat_tables(tables)
        # Rows are grouped by anatomy: a reset draws an anatomy, then a row.
        counts = np.array([t.size for t in tables])
        self._anatomy_first = jnp.asarray(np.cumsum(counts) - counts, jnp.int32)
        self._anatomy_rows = jnp.asarray(counts, jnp.int32)
        # The physics' own baked wall field (distance and gradient, one read
        # per contact sample; a few seconds to build).
        self.contact = physics.contact_field(self.grid, progress=progress)
        # The renderer's own compact copy of the SDF (cache-friendly, float16).
        self.field = render_grid_from_sdf(self.grid, layout="cells", progress=progress)

    # The fixed data a step reads, which ``replace`` may swap.
    DATA = ("tasks", "grid", "contact", "field")

    # The config fields that only enter the step's arithmetic: changing them
    # needs no new task table, grid, camera or fields.
    SETTINGS = ("w_distance", "w_angle", "w_progress", "w_off", "w_aim", "w_stall", "break_penalty",
                "goal_reward", "success_radius", "max_actions", "force_exit", "angle_exit",
                "path_exit", "proprio_scale", "prior", "endo_lead", "mask_undo", "mask_revisit",
                "stiffness_jitter", "insertion_jitter", "bend_jitter")

    def with_settings(self, **changes) -> BronchoEnv:
        """A shallow copy (the same fixed data, nothing rebuilt) with some of the
        config's ``SETTINGS`` changed (reward weights, exits, masks, jitter),
        checked as ``EnvConfig`` checks them. ``ValueError`` for a field that
        would need the env built again (case, task, image size, ...)."""
        bad = sorted(set(changes) - set(self.SETTINGS))
        if bad:
            raise ValueError(f"BronchoEnv.with_settings: {bad} change the fixed data; build a "
                             f"new BronchoEnv (settings: {', '.join(self.SETTINGS)})")
        return self._shallow(config=dataclasses.replace(self.config, **changes))

    def with_max_actions(self, max_actions: int) -> BronchoEnv:
        """A shallow copy (the same fixed data, nothing rebuilt) whose episodes are
        truncated after ``max_actions`` actions (``EnvConfig.max_actions``, checked)."""
        return self.with_settings(max_actions=max_actions)

    @property
    def data(self) -> EnvData:
        """The fixed data (``EnvData``: tasks, grid, contact, field) as one pytree."""
        return EnvData(**{k: getattr(self, k) for k in self.DATA})

    def replace(self, data: EnvData | None = None, **parts) -> BronchoEnv:
        """A shallow copy of this env with some of its fixed data replaced.

        ``data``: a whole ``EnvData`` (``env.data.replace(...)``); ``parts``: any
        of ``tasks`` (a ``TaskTable``), ``grid`` (the SDF grid), ``contact``
        (the physics' wall field) and ``field`` (the renderer's), applied after
        ``data``; all of the same structure as the originals. Nothing else is
        copied or rebuilt. Inside a jitted function that takes, say, the task
        table as an argument, ``env.replace(tasks=tasks)`` gives an env whose
        step reads that table, so a moved path or target does not compile the
        step again.
        """
        if data is not None:
            if not isinstance(data, EnvData):
                raise ValueError(f"BronchoEnv.replace: data must be an EnvData, got "
                                 f"{type(data).__name__}")
            parts = {**{k: getattr(data, k) for k in self.DATA}, **parts}
        bad = sorted(set(parts) - set(self.DATA))
        if bad:
            raise ValueError(f"BronchoEnv.replace: {bad} are not fixed data; "
                             f"replaceable: {self.DATA}")
        return self._shallow(**parts)

    def _shallow(self, **attrs) -> BronchoEnv:
        """A copy sharing every attribute but ``attrs``, which it sets; nothing rebuilt."""
        copy = type(self).__new__(type(self))
        copy.__dict__.update(self.__dict__, **attrs)
        return copy

    # -- the Brax contract ---------------------------------------------------
    @property
    def observation_size(self):
        c = self.camera
        return {
            "pixels/frames": (3, c.height, c.width, 3),
            "proprio": (3 * self.config.n_backbone,),
            "action_mask": (NUM_ACTIONS,),
            "actuation": (6,),
        }

    @property
    def action_size(self) -> int:
        return NUM_ACTIONS

    @property
    def backend(self) -> str:
        return "jaxbroncho"

    def reset(self, rng: jax.Array) -> State:
        """A new episode: a (drawn) anatomy and target, the robot at its initial
        insertion and bends, jittered (``insertion_jitter``, ``bend_jitter``).

        rng: a PRNG key. Its split's first two keys are those a reset drew
        the task and the stiffness from before the start was jittered, so
        with zero jitter a key gives the episode it gave then.
        """
        k_task, k_stiff, k_start = jax.random.split(rng, 3)
        task = self.draw_task(k_task)
        j = self.config.stiffness_jitter
        stiffness = jax.random.uniform(k_stiff, (2,), minval=1.0 - j, maxval=1.0 + j)
        model = self.robot_model(stiffness)
        robot = physics.init_state(model, self.contact, *self.insertion(task),
                                   actuation=self.start_actuation(model, k_start))
        frame, brightness = self._frame(model, robot)
        zero = jnp.zeros(())
        es = EnvState(
            robot=robot,
            frames=jnp.stack([frame] * 3),
            task=task.astype(jnp.int32),
            k=jnp.zeros((), jnp.int32),
            steps=jnp.zeros((), jnp.int32),
            travel=zero,
            force_max=zero,
            force_sum=zero,
            reason=jnp.asarray(EXIT_NONE, jnp.int32),
            stiffness=stiffness,
            last_action=jnp.asarray(-1, jnp.int32),
            brightness=brightness,
            restarted=jnp.zeros((), bool),
            blocked=jnp.zeros(NUM_ACTIONS, bool),
            visited=jnp.tile(robot.actuation.vector, (max(self.config.mask_revisit, 1), 1)),
        )
        k, _ = locate(
            physics.tip_pose(model, robot)[0], self.tasks.lines[task], self.tasks.num[task], es.k
        )
        es = es.replace(k=k)
        info = {"truncation": zero, "action_clipped": zero, "terms": self._zero_terms()}
        return State(
            pipeline_state=es,
            obs=self._obs(model, es),
            reward=zero,
            done=zero,
            metrics=self._metrics(es, robot, zero, jnp.zeros((), bool), brightness),
            info=info,
        )

    def restart(self, state: State) -> State:
        """``state``, a running episode's, as the first state of a new episode:
        the robot, frames, task, stiffness and path branch kept, the episode's
        counters (actions, travel, force statistics, exit) started afresh and
        ``restarted`` set. For a training curriculum that restarts episodes
        deep in the airway (``CachedAutoReset.restart_spread``). The
        observation is the state's own: robot, frames and branch are kept."""
        es: EnvState = state.pipeline_state
        zero = jnp.zeros((), es.travel.dtype)
        es = es.replace(steps=jnp.zeros_like(es.steps), travel=zero, force_max=zero,
                        force_sum=zero, reason=jnp.asarray(EXIT_NONE, jnp.int32),
                        last_action=jnp.asarray(-1, jnp.int32), restarted=jnp.ones((), bool))
        info = dict(state.info)
        info.update(truncation=zero, action_clipped=zero, terms=self._zero_terms())
        return state.replace(
            pipeline_state=es, reward=zero, done=zero, info=info,
            metrics=self._metrics(es, es.robot, zero, es.robot.converged, es.brightness))

    @property
    def max_path_branches(self) -> int:
        """The most branches any reference path has (static; ``path_branch`` < it)."""
        return int(self.tasks.lines.shape[1])

    def path_branch(self, state: State) -> jax.Array:
        """() int32: the branch of its reference path an episode's tip is in (0 =
        the trachea), for spreading restarts over depth."""
        return state.pipeline_state.k.astype(jnp.int32)

    def draw_task(self, key: jax.Array) -> jax.Array:
        """() int32: the task row of a reset, from its key: uniform over the rows
        (one anatomy), or an anatomy uniformly, then one of its targets."""
        if len(self.airways) == 1:
            task = jax.random.randint(key, (), 0, self.tasks.size)
        else:
            k_anatomy, k_row = jax.random.split(key)
            a = jax.random.randint(k_anatomy, (), 0, len(self.airways))
            task = self._anatomy_first[a] + jax.random.randint(k_row, (), 0, self._anatomy_rows[a])
        return task.astype(jnp.int32)

    def step(self, state: State, action: jax.Array) -> State:
        """One action. ``action``: () int in [0, 12); out of range raises (concrete)
        or is clipped and flagged in ``info['action_clipped']`` (traced)."""
        action, clipped = self.check_action(action)
        cfg = self.config
        es: EnvState = state.pipeline_state
        model = self.robot_model(es.stiffness)
        if cfg.prior:
            action = self.apply_prior(es, action)
        tip_before, rot_before = physics.tip_pose(model, es.robot)
        robot = physics.apply_action(model, es.robot, action)
        robot = physics.solve(model, self.contact, robot, *self.insertion(es.task))
        tip, rot = physics.tip_pose(model, robot)
        frame, brightness = self._frame(model, robot)

        t = self.tasks
        lines, num = t.lines[es.task], t.num[es.task]
        k, path_dist = locate(tip, lines, num, es.k)
        robot_dir, branch_dir = self.directions(robot, es.task, k)
        f_now = physics.contact_force_max(robot)
        progress = remaining_path(tip_before, lines, num, es.k) - remaining_path(tip, lines, num, k)
        reward, reason, terms = reward_and_exit(
            cfg, tip, robot_dir, branch_dir, t.ends[es.task, k], t.target[es.task], f_now,
            path_dist, progress,
        )
        # The approach to the path (its distance before the step less after) and
        # the aim (how much nearer the tip's direction turned to the path ahead),
        # computed only where weighted: the config is static, and the default
        # step's program stays as small as before they existed.
        zero = jnp.zeros((), reward.dtype)
        terms["r_o"] = terms["r_m"] = zero
        if cfg.w_off:
            terms["r_o"] = (locate(tip_before, lines, num, es.k)[1] - path_dist).astype(
                reward.dtype)
            reward = reward + cfg.w_off * terms["r_o"]
        if cfg.w_aim:
            radius = t.radius[es.task]
            aim = (AIM_RADII, AIM_MIN, AIM_MAX)
            terms["r_m"] = (
                aim_misalignment(lines, num, radius, es.k, tip_before, rot_before[:, 2], *aim)
                - aim_misalignment(lines, num, radius, k, tip, rot[:, 2], *aim)
            ).astype(reward.dtype)
            reward = reward + cfg.w_aim * terms["r_m"]
        # The stall cost: the actuators stalled at their force limit against the wall.
        terms["r_s"] = -robot.stalled.astype(reward.dtype)
        reward = reward + cfg.w_stall * terms["r_s"]
        # An action that stalled before a quarter of its step (or was clipped to
        # a no-op) joins the blocked set; one that moved the robot clears it.
        step_size = safe_norm(action_delta(model, action, robot.theta.dtype))
        moved = safe_norm(robot.actuation.vector - es.robot.actuation.vector)
        has_moved = moved >= BLOCKED_FRACTION * step_size
        blocked = self.next_blocked(es.blocked, action, has_moved)
        visited = self.next_visited(es.visited, robot.actuation.vector, has_moved)
        steps = es.steps + 1
        numerical = robot.nonfinite
        timeout = (steps >= cfg.max_actions) & (reason == EXIT_NONE)
        reason = jnp.where(numerical, EXIT_NUMERICAL, jnp.where(timeout, EXIT_TIME, reason))
        # A numerical failure is no fault of the policy: no reward, and it is
        # a truncation (bootstrap), like the time limit.
        reward = jnp.where(numerical, 0.0, reward)
        done = (reason != EXIT_NONE).astype(jnp.float32)
        truncation = (timeout | numerical).astype(jnp.float32)

        es = es.replace(
            robot=robot,
            frames=jnp.concatenate([es.frames[1:], frame[None]], 0),
            k=k,
            steps=steps,
            travel=es.travel + safe_norm(tip - tip_before),
            force_max=jnp.maximum(es.force_max, f_now),
            force_sum=es.force_sum + f_now,
            reason=reason,
            last_action=action.astype(jnp.int32),
            brightness=brightness,
            blocked=blocked,
            visited=visited,
        )
        info = dict(state.info)
        info.update(truncation=truncation, action_clipped=clipped.astype(jnp.float32), terms=terms)
        return state.replace(
            pipeline_state=es,
            obs=self._obs(model, es),
            reward=reward,
            done=done,
            metrics=self._metrics(es, robot, f_now, robot.converged, brightness),
            info=info,
        )

    # -- pieces ----------------------------------------------------------------
    @staticmethod
    def check_action(action) -> tuple[jax.Array, jax.Array]:
        """Validate an action: concrete ones must be ints in [0, 12) (ValueError,
        ``physics.check_action``); traced ones are clipped into range. Returns
        (action int32, clipped flag)."""
        physics.check_action(action)
        a = jnp.asarray(action)
        a = (
            a.astype(jnp.int32)
            if jnp.issubdtype(a.dtype, jnp.integer)
            else jnp.round(a).astype(jnp.int32)
        )
        clipped = (a < 0) | (a >= NUM_ACTIONS)
        return jnp.clip(a, 0, NUM_ACTIONS - 1), clipped

    def allowed_actions(self, es: EnvState) -> jax.Array:
        """(12,) bool: the convenience prior's mask (sheath before generation 3)."""
        sheath = es.k < PRIOR_GENERATION
        return jnp.where(jnp.arange(NUM_ACTIONS) < SHEATH_ACTIONS, sheath, ~sheath)

    def action_mask(self, model: physics.RobotModel, es: EnvState) -> jax.Array:
        """(12,) bool: the actions that would still move the robot's actuation
        (``physics.action_moves``): False for one at its limit, which the step
        would clip to a no-op (the sheath bend at its 1.57 rad disc, the
        endoscope at its full extension), and for one found blocked against
        the wall since the robot last moved (``EnvState.blocked``; with
        ``mask_undo`` also the inverse of the last action that moved it; if
        that leaves none, the blocked ones count again), and with
        ``mask_revisit`` for one that would return to a recently visited
        actuation (``revisits``; dropped first if that leaves none), and with
        ``endo_lead`` for extending the endoscope further than that past its
        initial extension before generation 3. Under ``prior`` an action
        is judged by the action it is mapped to. The observation's
        ``action_mask``; a policy may use it to leave spent actions out
        (``PPOConfig.mask_actions``).
        """
        targets = physics.action_targets(model, es.robot.actuation)  # (12, 6)
        moves = physics.action_moves(model, es.robot.actuation, BLOCKED_FRACTION, targets)
        free = moves & ~es.blocked
        fresh = free & ~self.revisits(model, es, targets)
        moves = jnp.where(jnp.any(fresh), fresh, jnp.where(jnp.any(free), free, moves))
        if self.config.endo_lead:
            # Before the prior's hand-over the endoscope leads the sheath by at
            # most endo_lead: further forward moves are the sheath's.
            lead = es.robot.actuation.extension - self.robot_config.extension_init
            held = (es.k < PRIOR_GENERATION) & (lead >= self.config.endo_lead - 1e-6)
            led = moves & ~(held & (jnp.arange(NUM_ACTIONS) == SHEATH_ACTIONS))
            moves = jnp.where(jnp.any(led), led, moves)
        if self.config.prior:
            moves = moves[self.apply_prior(es, jnp.arange(NUM_ACTIONS))]
        return moves

    def directions(self, robot: physics.RobotState, task: jax.Array, k: jax.Array):
        """(robot_dir (3,), branch_dir (3,)), m, unnormalised: the tip's direction
        (its last two elements' chord) and that of the task's path branch k, whose
        angle the reward's r_a and the angle exit measure."""
        t = self.tasks
        return robot.nodes[-1] - robot.nodes[-3], t.ends[task, k] - t.starts[task, k]

    def revisits(self, model: physics.RobotModel, es: EnvState,
                 targets: jax.Array | None = None) -> jax.Array:
        """(12,) bool: the actions whose commanded actuation (``physics.action_targets``)
        is within half a step (``physics.step_units``) in every slot of one in
        ``EnvState.visited`` (all False when ``mask_revisit`` is 0). ``targets``:
        ``physics.action_targets`` of the state's actuation (12, 6), where the
        caller has it."""
        if not self.config.mask_revisit:
            return jnp.zeros(NUM_ACTIONS, bool)
        if targets is None:
            targets = physics.action_targets(model, es.robot.actuation)  # (12, 6)
        unit = physics.step_units(model, targets.dtype)
        gap = jnp.max(jnp.abs(targets[:, None, :] - es.visited[None]) / unit, axis=-1)  # (12, H)
        return jnp.any(gap < 0.5, axis=-1)

    def next_visited(self, visited: jax.Array, actuation: jax.Array, moved: jax.Array):
        """(H, 6): ``EnvState.visited`` after a step that reached ``actuation`` (6,);
        unchanged unless it ``moved`` (() bool, as in ``next_blocked``)."""
        if not self.config.mask_revisit:
            return visited
        return jnp.where(moved, jnp.concatenate([visited[1:], actuation[None]]), visited)

    def next_blocked(self, blocked: jax.Array, action: jax.Array, moved: jax.Array) -> jax.Array:
        """(12,) bool: ``EnvState.blocked`` after a step of ``action`` (() int).

        ``moved`` (() bool): the step moved the actuation by at least
        ``BLOCKED_FRACTION`` of the action's step. An action that did not joins
        the set; one that did clears it, or with ``mask_undo`` leaves only its
        inverse (the same slot's other sign, index ^ 1) in it.
        """
        ids = jnp.arange(NUM_ACTIONS)
        after_move = (ids == jnp.bitwise_xor(action.astype(jnp.int32), 1)) if \
            self.config.mask_undo else jnp.zeros(NUM_ACTIONS, bool)
        return jnp.where(moved, after_move, blocked | (ids == action))

    def apply_prior(self, es: EnvState, action: jax.Array) -> jax.Array:
        """Map an action of the disallowed tube to the same action of the allowed one."""
        base = action % SHEATH_ACTIONS
        return jnp.where(es.k < PRIOR_GENERATION, base, base + SHEATH_ACTIONS)

    def start_actuation(self, model: physics.RobotModel, key: jax.Array) -> physics.Actuation:
        """The first actuation of an episode: ``model.act_init`` (m, rad) with the
        insertion and the four bend angles moved by uniform draws of at most
        ``insertion_jitter`` and ``bend_jitter``, clipped to the model's limits
        (which only a robot started at its limits needs)."""
        cfg = self.config
        k_insert, k_bend = jax.random.split(key)
        dt = model.act_init.dtype
        insert = jax.random.uniform(k_insert, (), dt, -1.0, 1.0) * cfg.insertion_jitter
        bends = jax.random.uniform(k_bend, (4,), dt, -1.0, 1.0) * cfg.bend_jitter
        # Actuation.vector: insertion, sheath xOz, yOz, extension, endo xOz, yOz.
        delta = jnp.stack([insert, bends[0], bends[1], jnp.zeros((), dt), bends[2], bends[3]])
        act, _ = clip_actuation(model, physics.Actuation.from_vector(model.act_init + delta))
        return act

    def insertion(self, task: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Insertion point (3,) m and unit direction (3,) of a task row's anatomy."""
        return self.tasks.entry[task], self.tasks.entry_dir[task]

    def robot_model(self, stiffness: jax.Array) -> physics.RobotModel:
        """The robot model with Young's moduli scaled by ``stiffness`` (2,) (sheath, endoscope)."""
        rc = self.robot_config
        return physics.with_youngs_moduli(
            self.model, rc.sheath_E * stiffness[0], rc.endo_E * stiffness[1], rc
        )

    def _frame(self, model, robot) -> tuple[jax.Array, jax.Array]:
        """The new camera frame from the robot's tip.

        Returns:
          frame: (H, W, 3) uint8 (non-finite pixels, if any, are black).
          brightness: () float in [0, 1]: the frame's mean intensity (the
            metric ``step/brightness``: low while the camera looks down the
            lumen, high when it faces the wall).

        The mean is also what keeps the step fast on XLA:CPU: with no second
        use of the float image, XLA fuses all of the shading into the uint8
        conversion and the frame stack's concatenate and evaluates it once
        per output byte, unvectorised (1.1 s of a 2.0 s step at batch 1024;
        docs/log/env.md). With two uses, the image is materialised once (shading
        is too expensive to duplicate) and the conversion is a cheap copy.
        The mean goes into ``EnvState.brightness`` as well as the metrics:
        a caller that keeps only the state and observation (the cached
        auto-reset's ``refresh``) would otherwise let XLA drop it, and the
        reset's three-frame stack then shaded every byte three times (9.1 of
        9.5 s of a batch-128 refresh, docs/log/env.md).
        """
        pos, rot = physics.tip_pose(model, robot)
        rgb, _ = render(self.camera, self.field, pos, rot)
        rgb = jnp.clip(jnp.where(jnp.isfinite(rgb), rgb, 0.0), 0.0, 1.0)
        return jnp.round(rgb * 255.0).astype(jnp.uint8), jnp.mean(rgb)

    def _obs(self, model, es: EnvState) -> dict:
        pts = physics.backbone(model, es.robot, self.config.n_backbone)
        proprio = ((pts - self.tasks.entry[es.task]) / self.config.proprio_scale).reshape(-1)
        return {
            "pixels/frames": es.frames,
            "proprio": jnp.where(jnp.isfinite(proprio), proprio, 0.0),
            "action_mask": self.action_mask(model, es),
            "actuation": self.actuation_obs(model, es.robot.actuation),
        }

    @staticmethod
    def actuation_obs(model: physics.RobotModel, act: physics.Actuation) -> jax.Array:
        """(6,) float32: the actuation (``Actuation.vector`` layout: insertion,
        sheath bends, extension, endoscope bends) scaled from [act_lo, act_hi]
        onto [-1, 1], what the robot's motor encoders report."""
        lo, hi = model.act_lo, model.act_hi
        return (2.0 * (act.vector - lo) / (hi - lo) - 1.0).astype(jnp.float32)

    def _metrics(self, es: EnvState, robot, f_now, converged, brightness) -> dict:
        steps = jnp.maximum(es.steps, 1)
        length = self.tasks.length[es.task]
        return {
            "step/force_max": f_now,
            "step/converged": converged.astype(jnp.float32),
            "step/brightness": brightness,
            "episode/success": (es.reason == EXIT_SUCCESS).astype(jnp.float32),
            "episode/actions": es.steps.astype(jnp.float32),
            "episode/tl": es.travel / length,
            "episode/f_max": es.force_max,
            "episode/f_mean": es.force_sum / steps,
            "episode/generation": es.k.astype(jnp.float32),
            "episode/exit_reason": es.reason.astype(jnp.float32),
            "episode/anatomy": self.tasks.anatomy[es.task].astype(jnp.float32),
            "episode/restarted": es.restarted.astype(jnp.float32),
        }

    @staticmethod
    def _zero_terms() -> dict:
        z = jnp.zeros(())
        return {name: z for name in ("r_d", "r_a", "r_p", "r_b", "r_g", "angle", "r_s", "r_o",
                                     "r_m")}

