"""Configuration of the bronchoscopy environment (reward, exits, sensors, tasks).

Frozen and validated at construction; see ``EnvConfig`` for every default and
its unit. Knows nothing of agents.
"""

from __future__ import annotations

import dataclasses
import math

from jaxbroncho.airways.config import (
    CASES,
    LOBES,
    MAX_SUPPORTED_GENERATION,
    AirwayConfig,
    case_file_meta,
    is_case_file,
)
from jaxbroncho.airways.tasks import task_spec
from jaxbroncho.checks import check_number

RANDOM = "random"
# Each default-size anatomy adds ~3.7 GB of memory (its SDF grid, the physics'
# and the renderer's fields): 2 anatomies peaked at 7.7 GB, 1 at 4.0 GB.
MAX_ANATOMIES = 8

# Why an episode ended (``metrics['episode/exit_reason']``).
EXIT_NONE, EXIT_SUCCESS, EXIT_FORCE, EXIT_ANGLE, EXIT_DISTANCE, EXIT_TIME, EXIT_NUMERICAL = range(7)
EXIT_NAMES = ("running", "success", "force", "angle", "distance", "max_actions", "numerical")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The environment's settings (units in brackets).

    Task:
      case: airway case name ('default', 'case1', ...), or the path of an
        imported case file (``.npz``, ``python -m jaxbroncho.airways.load``).
      task: 'UL5', 'UR5', 'LL5', 'LOBE:GEN[:RULE]', or 'random' (a target is
        sampled at every reset among ``random_generations`` x ``random_lobes``).
      random_generations: inclusive generation range of random targets.
      random_lobes: lobes of random targets.
    Reward (paper Eq. 1-5, and two terms of ours):
    R = w_distance * r_d + w_angle * r_a + w_progress * r_p + w_off * r_o + w_aim * r_m
        + w_stall * r_s + r_b + r_g.
      w_distance: weight of r_d = -||tip - g_k|| [1/m].
      w_angle: weight of r_a = -(exp(angle / pi) - 1) [-].
      w_progress: weight of r_p, the step's progress along the reference
        path: the path length still to go before the step less after it [m]
        (``reward.remaining_path``) [1/m; 0 = the paper's reward]. Unlike
        r_d, whose goal g_k jumps to the next branch's end when the tip
        enters it (so that entering costs reward), it never pays for
        waiting: it is a potential difference, summing to the path covered.
      w_off: weight of r_o, the step's approach to the reference path: the
        tip's distance from the path before the step less after it [m]
        (``locate``) [1/m; 0 = off, the paper's reward]. A potential
        difference like r_p: with both, the potential is -(path to go +
        (w_off / w_progress) x distance off the path), so a tip that leaves
        the path into a wrong branch pays for every millimetre at once
        (r_p alone pays nothing there until the ``path_exit``) and earns it
        back by returning.
      w_aim: weight of r_m, the step's turn towards the path ahead: the angle
        between the tip's direction and the path point 4 branch radii
        (5-20 mm) past its projection, before the step less after it [rad]
        (``reward.aim_misalignment``, the look-ahead explorer's misalignment)
        [1/rad; 0 = off]. A potential difference too: a bend that points
        the tip into the next branch pays at once, where r_p pays only for
        the insertion that follows it.
      w_stall: weight of r_s = -1 on a step whose actuators stalled at their
        force limit against the wall (``RobotState.stalled``), 0 otherwise [-;
        0 = the paper's reward]. The actuators stall at 2 N, below the 3 N
        force exit, so without it pushing on a wall costs nothing.
      break_penalty: r_b on an exit [-].
      goal_reward: r_g on success [-].
    Ends:
      success_radius: tip-to-target distance that counts as reached [m]
        (the biopsy tool's length, 7 mm).
      max_actions: truncation (not termination) after this many actions.
      force_exit: exit when the largest wall contact force exceeds this [N].
      angle_exit: exit when the robot-to-branch angle exceeds this [rad].
      path_exit: exit when the tip is farther than this from the path [m].
    Sensors:
      image_size: square camera resolution [px].
      fov_deg: camera field of view [deg].
      n_backbone: backbone points B_1..B_n in the observation.
      proprio_scale: backbone coordinates are (B - entry) / proprio_scale [m].
    Options:
      prior: the paper's convenience prior: sheath actions only before
        generation 3, endoscope actions only from generation 3 on (an action of
        the other tube is mapped to the same action of the allowed one).
      endo_lead: the most the endoscope may lead the sheath before generation 3
        (the prior's hand-over): the ``action_mask`` leaves out extending the
        endoscope further past its initial extension, so forward moves there
        are the sheath's [m; 0 = off, the default]. A softer form of the
        prior, as clinicians drive the sheath first (docs/agents.md): a
        policy free to extend the endoscope first ran out of its 120 mm
        before the upper lobe's turns in UL5.
      mask_undo: the observation's ``action_mask`` also leaves out the inverse
        of the last action that moved the robot (a bend back by the same
        step, a retraction after an insertion) until another action moves it,
        as the scripted explorer never undoes its last bend: a deterministic
        policy then cannot loop in the two-step cycle of an action and its
        inverse (``BronchoEnv.action_mask``; off by default, the paper's agent
        has all 12).
      mask_revisit: H, the actuations remembered (0 = off): the
        ``action_mask`` also leaves out an action whose commanded actuation
        (``physics.action_targets``) is within half a step, in every slot, of
        one of the last H actuations the robot moved to (``EnvState.visited``,
        the current one included), so that a deterministic policy cannot
        loop in a cycle of up to H + 1 moves; if that leaves none, the rule
        is dropped (``BronchoEnv.action_mask``). Off by default.
      stiffness_jitter: domain randomisation of both Young's moduli, a factor
        drawn uniformly in [1 - j, 1 + j] at every reset [-].
      insertion_jitter: the start's sheath insertion is the robot's
        ``insertion_init`` plus a draw uniform in [-j, j] at every reset, so
        that trials differ [m, 0-10 mm; 3 mm = one insertion action; 0 = a
        fixed start].
      bend_jitter: the start's bend of each tube in each of its two planes
        (sheath and endoscope, xOz and yOz) is a draw uniform in [-j, j] at
        every reset, instead of straight [rad, 0-0.5; 0 = straight].
      anatomies: domain randomisation of the anatomy: the case's tree and
        ``anatomies - 1`` more grown with the same settings from the seeds
        after the case's (``anatomy_configs``); each reset draws one uniformly,
        then a target in it [1-8; 1 = off; ~3.7 GB each at the default size].
    """

    case: str = "default"
    task: str = "UL5"
    random_generations: tuple[int, int] = (2, 5)
    random_lobes: tuple[str, ...] = LOBES
    w_distance: float = 10.0
    w_angle: float = 0.1
    w_progress: float = 0.0
    w_off: float = 0.0
    w_aim: float = 0.0
    w_stall: float = 0.0
    break_penalty: float = -20.0
    goal_reward: float = 10.0
    success_radius: float = 7e-3
    max_actions: int = 500
    force_exit: float = 3.0
    angle_exit: float = 1.9
    path_exit: float = 12e-3
    image_size: int = 64
    fov_deg: float = 110.0
    n_backbone: int = 16
    proprio_scale: float = 0.1
    prior: bool = False
    endo_lead: float = 0.0
    mask_undo: bool = False
    mask_revisit: int = 0
    stiffness_jitter: float = 0.0
    insertion_jitter: float = 3e-3
    bend_jitter: float = 0.05
    anatomies: int = 1

    def __post_init__(self):
        c = "EnvConfig"
        if is_case_file(self.case):  # an imported airway: the file must be a case file
            case_file_meta(self.case)
            if self.anatomies != 1:
                raise ValueError("EnvConfig.anatomies must be 1 for an imported case (its "
                                 "tree is not grown, so no other anatomies can be)")
        elif self.case not in CASES:
            raise ValueError(f"EnvConfig.case {self.case!r} unknown; known: {', '.join(CASES)}")
        if self.task != RANDOM:
            task_spec(self.task)  # raises a ValueError naming the problem
        g0, g1 = self.random_generations
        for g in (g0, g1):
            check_number(c, "random_generations", g, 1, MAX_SUPPORTED_GENERATION,
                         integer=True)
        if not g0 <= g1:
            raise ValueError(
                f"EnvConfig.random_generations = {self.random_generations!r} must "
                f"satisfy 1 <= lo <= hi <= {MAX_SUPPORTED_GENERATION}"
            )
        bad = [lobe for lobe in self.random_lobes if lobe not in LOBES]
        if bad or not self.random_lobes:
            raise ValueError(
                f"EnvConfig.random_lobes {self.random_lobes!r}: use lobes from {LOBES}"
            )
        check_number(c, "w_distance", self.w_distance, 0.0, 1e4)
        check_number(c, "w_angle", self.w_angle, 0.0, 1e4)
        check_number(c, "w_progress", self.w_progress, 0.0, 1e5)
        check_number(c, "w_off", self.w_off, 0.0, 1e5)
        check_number(c, "w_aim", self.w_aim, 0.0, 1e4)
        check_number(c, "w_stall", self.w_stall, 0.0, 1e4)
        check_number(c, "break_penalty", self.break_penalty, -1e4, 0.0)
        check_number(c, "goal_reward", self.goal_reward, 0.0, 1e4)
        check_number(c, "success_radius", self.success_radius, 1e-4, 0.1)
        check_number(c, "max_actions", self.max_actions, 1, 100_000, integer=True)
        check_number(c, "force_exit", self.force_exit, 1e-3, 1e3)
        check_number(c, "angle_exit", self.angle_exit, 0.1, math.pi)
        check_number(c, "path_exit", self.path_exit, 1e-3, 0.2)
        check_number(c, "image_size", self.image_size, 8, 1024, integer=True)
        check_number(c, "fov_deg", self.fov_deg, 20.0, 170.0)
        check_number(c, "n_backbone", self.n_backbone, 3, 256, integer=True)
        check_number(c, "proprio_scale", self.proprio_scale, 1e-3, 10.0)
        if not isinstance(self.mask_undo, bool):
            raise ValueError(f"EnvConfig.mask_undo must be a bool, got {self.mask_undo!r}")
        check_number(c, "mask_revisit", self.mask_revisit, 0, 64, integer=True)
        check_number(c, "endo_lead", self.endo_lead, 0.0, 0.2)
        check_number(c, "stiffness_jitter", self.stiffness_jitter, 0.0, 0.9)
        # 10 mm: the default robot's insertion_init (20 mm) less insertion_min.
        check_number(c, "insertion_jitter", self.insertion_jitter, 0.0, 1e-2)
        check_number(c, "bend_jitter", self.bend_jitter, 0.0, 0.5)
        check_number(c, "anatomies", self.anatomies, 1, MAX_ANATOMIES, integer=True)

    def replace(self, **changes) -> EnvConfig:
        return dataclasses.replace(self, **changes)


def anatomy_configs(base: AirwayConfig, n: int) -> list[AirwayConfig]:
    """``base`` and ``n - 1`` anatomies grown from the same settings and the next seeds.

    Named ``<base.name>-seed<seed>`` (the name keys the grid cache).
    """
    return [base] + [
        base.replace(name=f"{base.name}-seed{base.seed + i}", seed=base.seed + i)
        for i in range(1, n)
    ]
