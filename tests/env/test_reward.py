"""The paper's reward (Eq. 1-5), exits and path location, against hand values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.env.config import (
    EXIT_ANGLE,
    EXIT_DISTANCE,
    EXIT_FORCE,
    EXIT_NONE,
    EXIT_SUCCESS,
    EnvConfig,
)
from jaxbroncho.env.reward import (
    aim_misalignment,
    angle_between,
    locate,
    remaining_path,
    reward_and_exit,
)

CFG = EnvConfig(w_distance=10.0, w_angle=0.5)


def call(
    tip=(0, 0, -0.05),
    robot_dir=(0, 0, -1),
    branch_dir=(0, 0, -1),
    goal=(0, 0, -0.06),
    target=(0, 0, -0.2),
    force=0.0,
    dist=0.0,
    progress=0.0,
    cfg=CFG,
):
    f = lambda *a: jnp.asarray(a[0], jnp.float32)  # noqa: E731
    return reward_and_exit(
        cfg,
        f(tip),
        f(robot_dir),
        f(branch_dir),
        f(goal),
        f(target),
        jnp.float32(force),
        jnp.float32(dist),
        jnp.float32(progress),
    )


def test_distance_and_angle_terms():
    r, reason, t = call(robot_dir=(0, 1, -1))
    angle = math.pi / 4
    assert float(t["r_d"]) == pytest.approx(-0.01, rel=1e-5)
    assert float(t["r_a"]) == pytest.approx(-(math.exp(angle / math.pi) - 1), rel=1e-5)
    assert int(reason) == EXIT_NONE
    assert float(r) == pytest.approx(10 * -0.01 + 0.5 * float(t["r_a"]), rel=1e-5)


@pytest.mark.parametrize(
    "kw, reason, bonus",
    [
        (dict(force=5.0), EXIT_FORCE, -20.0),
        (dict(robot_dir=(0, 0, 1)), EXIT_ANGLE, -20.0),
        (dict(dist=0.05), EXIT_DISTANCE, -20.0),
        (dict(target=(0, 0.005, -0.05)), EXIT_SUCCESS, 10.0),
    ],
)
def test_exits_and_success(kw, reason, bonus):
    r, got, t = call(**kw)
    assert int(got) == reason
    base = 10 * float(t["r_d"]) + 0.5 * float(t["r_a"])
    assert float(r) == pytest.approx(base + bonus, rel=1e-5)


NEAR_TARGET = (0, 0.005, -0.05)  # 5 mm from the tip: within the 7 mm success radius
STEEP = (0, math.sin(2.0), -math.cos(2.0))  # 2.0 rad from the branch (exit at 1.9)


@pytest.mark.parametrize(
    "kw, reason",
    [
        # Reaching the target wins over every exit of the same step.
        (dict(target=NEAR_TARGET, force=5.0, robot_dir=STEEP, dist=0.05), EXIT_SUCCESS),
        # Then force, angle and distance, in that order.
        (dict(force=5.0, robot_dir=STEEP, dist=0.05), EXIT_FORCE),
        (dict(robot_dir=STEEP, dist=0.05), EXIT_ANGLE),
        (dict(dist=0.05), EXIT_DISTANCE),
    ],
)
def test_which_exit_wins_when_several_hold(kw, reason):
    r, got, t = call(**kw)
    assert int(got) == reason
    # One exit, one penalty (or the goal reward), never both.
    assert (float(t["r_b"]), float(t["r_g"])) == ((0.0, 10.0) if reason == EXIT_SUCCESS
                                                  else (-20.0, 0.0))


@pytest.mark.parametrize(
    "inside, outside, reason",
    [
        # force_exit = 3 N; angle_exit = 1.9 rad; path_exit = 12 mm; success within 7 mm.
        (dict(force=2.99), dict(force=3.01), EXIT_FORCE),
        (dict(robot_dir=(0, math.sin(1.89), -math.cos(1.89))),
         dict(robot_dir=(0, math.sin(1.91), -math.cos(1.91))), EXIT_ANGLE),
        (dict(dist=0.0119), dict(dist=0.0121), EXIT_DISTANCE),
    ],
)
def test_each_exit_threshold(inside, outside, reason):
    assert int(call(**inside)[1]) == EXIT_NONE
    assert int(call(**outside)[1]) == reason


def test_success_radius_threshold():
    tip = np.array([0, 0, -0.05])
    assert int(call(target=tuple(tip + [0, 0.0069, 0]))[1]) == EXIT_SUCCESS
    assert int(call(target=tuple(tip + [0, 0.0071, 0]))[1]) == EXIT_NONE


def test_progress_term_is_weighted_and_reported():
    cfg = CFG.replace(w_progress=100.0)
    r0, _, t0 = call(cfg=cfg)
    r1, _, t1 = call(cfg=cfg, progress=0.003)  # 3 mm closer along the path
    assert float(t1["r_p"]) == pytest.approx(0.003, rel=1e-5)
    assert float(r1) - float(r0) == pytest.approx(0.3, rel=1e-4)
    # The paper's reward (w_progress = 0, the env's default) ignores it.
    assert float(call(progress=0.003)[0]) == pytest.approx(float(call()[0]), rel=1e-6)


def test_angle_between_is_safe():
    g = jax.grad(lambda u: angle_between(u, jnp.array([0.0, 0.0, 1.0])))(jnp.array([0.0, 0, 1]))
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(angle_between(jnp.array([1.0, 0, 0]), jnp.array([-1.0, 0, 0]))) == pytest.approx(
        math.pi, abs=1e-3
    )


def test_locate_advances_and_measures_distance():
    # A path of three straight branches along -z, x, then -z again.
    lines = jnp.array(
        [
            [[0, 0, 0], [0, 0, -0.05]],
            [[0, 0, -0.05], [0.03, 0, -0.05]],
            [[0.03, 0, -0.05], [0.03, 0, -0.08]],
            [[0.03, 0, -0.08], [0.03, 0, -0.08]],  # padding
        ],
        jnp.float32,
    )
    k, d = locate(jnp.array([0.001, 0, -0.02]), lines, jnp.int32(3), jnp.int32(0))
    assert int(k) == 0 and float(d) == pytest.approx(0.001, rel=1e-4)
    k, d = locate(jnp.array([0.02, 0.002, -0.05]), lines, jnp.int32(3), k)
    assert int(k) == 1 and float(d) == pytest.approx(0.002, rel=1e-4)
    # Back in the first branch: k stays (the reward keeps pulling deeper).
    k, _ = locate(jnp.array([0.0, 0, -0.01]), lines, jnp.int32(3), k)
    assert int(k) == 1


def test_locate_follows_a_path_that_doubles_back():
    # Down 50 mm, then a branch back up beside the first one (an upper lobe):
    # a tip in the first branch near its end is near the second too, but the
    # current branch must stay 0 until the tip reaches the turn.
    lines = jnp.array(
        [
            [[0, 0, 0], [0, 0, -0.05]],
            [[0, 0, -0.05], [0.008, 0, -0.055]],
            [[0.008, 0, -0.055], [0.008, 0, -0.02]],
            [[0.008, 0, -0.02], [0.008, 0, -0.02]],  # padding
        ],
        jnp.float32,
    )
    tip = jnp.array([0.005, 0, -0.03])  # 5 mm from branch 0, 3 mm from branch 2
    k, _ = locate(tip, lines, jnp.int32(3), jnp.int32(0))
    assert int(k) == 0
    k, _ = locate(jnp.array([0.004, 0, -0.052]), lines, jnp.int32(3), k)
    assert int(k) == 1


def _three_branch_path():
    # 50 mm down -z, 30 mm along x, 30 mm down -z; one padding row.
    return jnp.array(
        [
            [[0, 0, 0], [0, 0, -0.025], [0, 0, -0.05]],
            [[0, 0, -0.05], [0.015, 0, -0.05], [0.03, 0, -0.05]],
            [[0.03, 0, -0.05], [0.03, 0, -0.065], [0.03, 0, -0.08]],
            [[0.03, 0, -0.08], [0.03, 0, -0.08], [0.03, 0, -0.08]],
        ],
        jnp.float32,
    )


def test_remaining_path_against_hand_lengths():
    lines, num = _three_branch_path(), jnp.int32(3)
    rem = lambda p, k: float(remaining_path(jnp.array(p), lines, num, jnp.int32(k)))  # noqa: E731
    # 1 mm off the first branch, 20 mm down it: 30 + 30 + 30 mm to go.
    assert rem([0.001, 0, -0.02], 0) == pytest.approx(0.09, abs=1e-6)
    # At the first junction, counted on either branch: 60 mm.
    assert rem([0, 0, -0.05], 0) == pytest.approx(0.06, abs=1e-6)
    assert rem([0, 0, -0.05], 1) == pytest.approx(0.06, abs=1e-6)
    # Half-way down the last branch; past its end (clamped): 0.
    assert rem([0.03, 0, -0.065], 2) == pytest.approx(0.015, abs=1e-6)
    assert rem([0.03, 0, -0.09], 2) == pytest.approx(0.0, abs=1e-6)
    # Moving 3 mm along the path is 3 mm of progress, sideways none.
    a, b = rem([0.01, 0, -0.05], 1), rem([0.013, 0, -0.05], 1)
    assert a - b == pytest.approx(0.003, abs=1e-6)
    assert rem([0.01, 0.002, -0.05], 1) == pytest.approx(a, abs=1e-6)


def test_remaining_path_gradient_is_the_path_direction():
    lines = _three_branch_path()
    g = jax.grad(lambda p: remaining_path(p, lines, jnp.int32(3), jnp.int32(1)))(
        jnp.array([0.01, 0.001, -0.05])
    )
    np.testing.assert_allclose(np.asarray(g), [-1.0, 0.0, 0.0], atol=1e-4)


def test_aim_misalignment_against_hand_angles():
    """The aim point is ``clip(radii * radius[k], lo, hi)`` along the path past the tip's
    projection, around corners; the misalignment is the angle from the tip's direction
    to it, worked by hand on the three-branch path."""
    lines, num = _three_branch_path(), jnp.int32(3)
    radius = jnp.array([0.008, 0.004, 0.002, 0.002], jnp.float32)

    def mis(tip, direction, k):
        return float(aim_misalignment(lines, num, radius, jnp.int32(k), jnp.array(tip),
                                      jnp.array(direction, jnp.float32), 4.0, 0.005, 0.02))

    # On the first branch's axis, 20 mm down it: 4 x 8 mm clips to 20 mm, aim at z = -40 mm.
    assert mis([0, 0, -0.02], [0, 0, -1], 0) == pytest.approx(0.0, abs=1e-3)
    assert mis([0, 0, -0.02], [1, 0, 0], 0) == pytest.approx(math.pi / 2, abs=1e-3)
    # 2 mm off the axis, pointing down it: atan(2 / 20).
    assert mis([0.002, 0, -0.02], [0, 0, -1], 0) == pytest.approx(math.atan(0.1), abs=1e-3)
    # 10 mm above the first junction, on branch 0 (20 mm ahead): the aim is 10 mm
    # along x past the corner, at 45 degrees from straight down.
    assert mis([0, 0, -0.04], [0, 0, -1], 0) == pytest.approx(math.pi / 4, abs=1e-3)
    # On branch 1 (4 x 4 mm = 16 mm ahead), 10 mm along x: the aim is still on it,
    # straight ahead; 20 mm along x it lies 6 mm past the second corner, at
    # (0.03, 0, -0.056) from (0.02, 0, -0.05).
    assert mis([0.01, 0, -0.05], [1, 0, 0], 1) == pytest.approx(0.0, abs=1e-3)
    want = math.atan2(0.006, 0.01)
    assert mis([0.02, 0, -0.05], [1, 0, 0], 1) == pytest.approx(want, abs=1e-3)
