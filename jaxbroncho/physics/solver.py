"""Quasi-static equilibrium of the rod with wall contact: the stall search and the step.

The residual, its Jacobian and one damped Newton iteration are ``newton``'s.

``stall_search`` wraps Newton in a continuation on the actuation that models
force-limited actuators: the commanded change is solved from a warm start
linearised at the previous shape, and a part whose converged shape loads
the wall beyond ``force_limit`` is cut back to 1/2, 1/4 or none of it, so
the wall is never loaded beyond the limit and deep penetrations cannot
build up. The evaluation of the accepted line-search point is the next
iteration's, so an iteration costs one Jacobian and two residual
evaluations. Under ``vmap`` the search has its own batch rule
(``_search_batch``): after the first iterations only the robots still
iterating go on, compacted into smaller buffers, so the batch no longer
pays the slowest robot's iteration count on every lane.

The solution is differentiated implicitly (``jax.lax.custom_root``): the
tangent solves J dtheta = -dr/dparams with the exact Jacobian of r at the
accepted actuation, so gradients flow from actuation, material and the wall
to the shape without unrolling the iterations (the accepted fraction is
piecewise constant, and the search's outputs carry no tangent). A
non-finite result is rejected: the state keeps its last finite shape and
actuation and sets ``nonfinite``.
"""

from __future__ import annotations

from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import rod
from jaxbroncho.physics.actuation import Actuation
from jaxbroncho.physics.config import RobotModel
from jaxbroncho.physics.newton import (
    DIRECTION_REFINE,
    MU_MIN,
    MU_START,
    Eval,
    Problem,
    jacobian,
    predicted_gap,
    select,
)
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import ContactField, contact_forces

_FRACTIONS = (1.0, 0.5, 0.25, 0.0)  # stall search: tried parts of an actuation change
_EARLY_OVER = 4.0  # stall search: reject a trial whose iterate exceeds this x the limit


def _lerp(a: Actuation, b: Actuation, t) -> Actuation:
    return Actuation.from_vector(a.vector + t * (b.vector - a.vector))


@struct.dataclass
class _Search:
    """One robot's fixed data of a stall search (see ``stall_search``).

    entry (3,) m, base (3, 3), tip_force (3,) N: the ``Problem``; prev, cmd:
    ``Actuation`` of the previous shape and of the command; theta (N, 2) rad,
    converged () bool, residual () N m: the previous shape's; limit () N;
    v_pred (N, 2) rad: the move linearised at the previous shape.
    """

    entry: jax.Array
    base: jax.Array
    tip_force: jax.Array
    prev: Actuation
    cmd: Actuation
    theta: jax.Array
    converged: jax.Array
    residual: jax.Array
    limit: jax.Array
    v_pred: jax.Array


@struct.dataclass
class _Iterate:
    """The Newton loop's carry: theta (N, 2), its ``Eval``, stall trial k,
    iterations in this trial it, in all total, damping mu, done."""

    theta: jax.Array
    ev: Eval
    k: jax.Array
    it: jax.Array
    total: jax.Array
    mu: jax.Array
    done: jax.Array


# The stall search's layouts through a trace cache, as its evaluations
# (``newton.evaluate_traced_once``, which says why and why only here).
_layout_traced_once = jax.jit(rod.layout)


def _lay_of(model, s: _Search, k):
    frac = jnp.asarray(_FRACTIONS, s.theta.dtype)[k]
    return _layout_traced_once(model, _lerp(s.prev, s.cmd, frac))


def _guess(s: _Search, k):
    # Fraction 0 is the previous layout: start exactly at the previous
    # shape (moving it would add rounding that can exceed tol).
    frac = jnp.asarray(_FRACTIONS, s.theta.dtype)[k]
    return jnp.where(frac == 0.0, s.theta, s.theta + frac * s.v_pred)


def _search_start(model, grid, state, entry, base, tip_force):
    """(``_Search``, ``_Iterate``): the linearised warm start of the whole command."""
    dt = state.theta.dtype
    prev, cmd = state.solved_actuation, state.actuation
    kc = model.contact_stiffness
    held = jnp.where(state.converged, jnp.max(state.contact_force), 0.0)
    limit = jnp.maximum(model.force_limit, held)
    prob = Problem(model, grid, entry, base, tip_force, traced_once=True)
    # Warm start from the move linearised at the previous shape: along the
    # move (t in [0, 1]), theta(t) ~ theta_prev + t v with J v = -dr/dt and
    # phi_m(t) ~ phi_m + t (dphi_m/dt + dphi_m . dp_m(v)) (``predicted_gap``).
    # Pass 1 uses the contacts of the previous shape; pass 2 also counts as
    # touching the samples pass 1 sees closing their gap. (Starting the
    # search at the fraction this predicts to reach the force limit was too
    # pessimistic: the rod slides along the wall, which the linearisation
    # misses, and 35-40% of explorer commands stalled at 0.1-0.2 N.)
    lay_prev = _layout_traced_once(model, prev)

    def at(t):
        return prob.eval(state.theta, _layout_traced_once(model, _lerp(prev, cmd, t)))

    ev_p, ev_t = jax.jvp(at, (jnp.zeros((), dt),), (jnp.ones((), dt),))

    def rate(active):
        ch = jacobian(lay_prev, ev_p.kin, active, ev_p.phi, ev_p.normal,
                      (ev_p.dn, ev_p.dphi), ev_p.w, kc)
        v = ch.solve(MU_MIN, -ev_t.r, refine=DIRECTION_REFINE)
        v = jnp.where(jnp.all(jnp.isfinite(v)), v, 0.0)
        return v, predicted_gap(ev_p.kin, ev_t.phi, ev_p.dphi, v)

    touching = ev_p.phi > 0.0
    _, rise1 = rate(touching)
    closes = ~touching & (rise1 > 0) & (ev_p.phi + rise1 > 0)
    v_pred, _ = rate(touching | closes)
    s = _Search(entry=entry, base=base, tip_force=tip_force, prev=prev, cmd=cmd,
                theta=state.theta, converged=state.converged, residual=state.residual,
                limit=limit, v_pred=v_pred)
    lay0 = _lay_of(model, s, 0)  # the whole command first
    theta0 = _guess(s, 0)
    ev0 = prob.eval(theta0, lay0)
    conv0, _, fmax0 = prob.converged(lay0, ev0)
    zero = jnp.zeros((), jnp.int32)
    return s, _Iterate(theta=theta0, ev=ev0, k=zero, it=zero, total=zero,
                       mu=jnp.asarray(MU_START, dt), done=conv0 & (fmax0 <= limit))


def _search_iterate(model, grid, s: _Search, c: _Iterate, budget: int) -> _Iterate:
    """Newton iterations of the stall search until done or ``total`` reaches budget.

    A robot's iterates depend on its own data only, so stopping at a budget
    and carrying on later (``_search_batch``) repeats the same sequence.
    """
    prob = Problem(model, grid, s.entry, s.base, s.tip_force, traced_once=True)
    last = len(_FRACTIONS) - 1
    limit = s.limit

    def cond(c):
        return (c.total < budget) & ~c.done

    def body(c):
        lay = _lay_of(model, s, c.k)
        conv, _, fmax = prob.converged(lay, c.ev)
        accept = conv & ((fmax <= limit) | (c.k == last))
        d = prob.direction(c.theta, lay, c.ev, c.mu)
        # A trial whose root loads the wall past the limit stalls, and so does
        # one whose iterate is still far past it after ``trial_iters``
        # iterations. Slow convergence alone is no stall: early iterates of a
        # move into the wall overshoot the root's force, and commands that
        # take 10-25 iterations at 0.1 N of contact are common in the airway.
        over = (fmax > limit) & (conv | ((c.it + 1 >= model.trial_iters)
                                         & (fmax > _EARLY_OVER * limit)))
        reject = ~accept & (c.k < last) & over
        k_next = jnp.where(reject, c.k + 1, c.k)
        lay_next = _lay_of(model, s, k_next)
        g = _guess(s, k_next)
        stepped, ev_s, mu_next = prob.line_search(c.theta, lay, c.ev, d, c.mu, g, lay_next,
                                                  reject)
        theta_next = jnp.where(accept, c.theta, stepped)
        ev_next = select(accept, c.ev, ev_s)
        lay_n = select(reject, lay_next, lay)
        conv_n, _, fmax_n = prob.converged(lay_n, ev_next)
        done = conv_n & ((fmax_n <= limit) | (k_next == last))
        return _Iterate(theta=theta_next, ev=ev_next, k=k_next,
                        it=jnp.where(reject, 0, c.it + 1),
                        total=c.total + (~accept).astype(jnp.int32), mu=mu_next, done=done)

    return jax.lax.while_loop(cond, body, c)


def _search_result(model, s: _Search, c: _Iterate):
    """``stall_search``'s outputs from the final iterate."""
    last = len(_FRACTIONS) - 1
    prob = Problem(model, None, s.entry, s.base, s.tip_force)
    conv, res, _ = prob.converged(_lay_of(model, s, c.k), c.ev)
    # Out of budget before the tolerance: keep the previous shape instead (a
    # stall), so an unconverged iterate (possibly deep in the wall) is never
    # what the next step starts from. (Carrying such iterates over left 0.6%
    # of random-action steps unconverged, and 10 of 80 UL5 explorer trials on
    # the 3 N force exit.)
    back = ~conv & (c.k != last)
    k = jnp.where(back, last, c.k)
    theta = jnp.where(back, s.theta, c.theta)
    conv = jnp.where(back, s.converged, conv)
    res = jnp.where(back, s.residual, res)
    return jnp.asarray(_FRACTIONS, s.theta.dtype)[k], theta, c.total, conv, res


def _search_one(model, grid, state, entry, base, tip_force):
    s, c = _search_start(model, grid, state, entry, base, tip_force)
    return _search_result(model, s, _search_iterate(model, grid, s, c, model.max_iters))


# Tail compaction under vmap: the whole batch runs the first budget, then the
# robots still iterating continue in buffers of batch / divisor lanes up to
# each next budget (the last is ``max_iters``), as many buffers as they fill.
_TAIL = ((4, 1), (8, 4), (12, 16), (None, 64))  # (total iterations reached, batch divisor)
# Smaller batches run the plain vmapped loop: their tail is short, and each
# stage traces the Newton loop again (compilation 12 -> 32-45 s at batch 1024).
_COMPACT_MIN_BATCH = 64


def _search_batch(axis_size, in_batched, model, grid, state, entry, base, tip_force):
    """``custom_vmap`` rule of the search: same per-robot result, compacted tail.

    Under plain ``vmap`` the ``while_loop`` runs every lane until the slowest
    robot of the batch is done (4 iterations on average, 16-32 for the
    slowest of 1024). Here each stage runs only a buffer of the robots that
    are still iterating (picked by ``top_k``), gathered from the batch and
    scattered back, until none is left below the stage's budget; a robot
    never misses an iteration it would have had, it only shares its lanes
    with fewer others.
    """
    mb, gb = in_batched[0], in_batched[1]

    def axes(b):
        return jax.tree_util.tree_map(lambda x: 0 if x else None, b)

    s, c = jax.vmap(_search_start, in_axes=tuple(axes(b) for b in in_batched))(
        model, grid, state, entry, base, tip_force)

    def run(budget, model, grid, s, c):
        return jax.vmap(partial(_search_iterate, budget=budget),
                        in_axes=(axes(mb), axes(gb), 0, 0))(model, grid, s, c)

    tail = _TAIL if axis_size >= _COMPACT_MIN_BATCH else ((None, 1),)
    for budget, div in tail:
        budget = model.max_iters if budget is None else min(budget, model.max_iters)
        size = -(-axis_size // div)
        if size >= axis_size:
            c = run(budget, model, grid, s, c)
            continue

        def pending(c, budget=budget):
            return ~c.done & (c.total < budget)

        def buffer(c, budget=budget, size=size):
            _, idx = jax.lax.top_k(pending(c, budget).astype(jnp.float32), size)

            def take(t, b=None):
                b = jax.tree_util.tree_map(lambda _: True, t) if b is None else b
                return jax.tree_util.tree_map(lambda x, bx: x[idx] if bx else x, t, b)

            sub = run(budget, take(model, mb), take(grid, gb), take(s), take(c))
            return jax.tree_util.tree_map(lambda x, y: x.at[idx].set(y), c, sub)

        c = jax.lax.while_loop(lambda c, p=pending: jnp.any(p(c)), buffer, c)
    out = jax.vmap(_search_result, in_axes=(axes(mb), 0, 0))(model, s, c)
    return out, jax.tree_util.tree_map(lambda _: True, out)


_search_v = jax.custom_batching.custom_vmap(_search_one)
_search_v.def_vmap(_search_batch)


@jax.custom_jvp
def stall_search(model: RobotModel, grid, state: RobotState, entry: jax.Array,
                 base: jax.Array, tip_force: jax.Array):
    """Largest admissible fraction of the commanded actuation change, and its shape.

    The feeder is force limited and the tendons are tension limited, so a
    robot that is blocked by the wall stalls instead of loading it without
    bound. Modelled as continuation with backtracking on the actuation over
    the fractions ``_FRACTIONS`` (1, 1/2, 1/4, 0) of the move from
    ``state.solved_actuation`` to ``state.actuation``, starting with all of
    it. The move is first linearised at the previous shape
    (``predicted_gap``) and the linear solution is the warm start (better
    than carrying the old curvature over, because it already leans on the
    wall). A fraction is replaced by the next smaller one when its
    converged shape loads the wall beyond max(``model.force_limit``, the
    force the robot already holds), or when its iterate still exceeds
    ``_EARLY_OVER`` x the limit after ``model.trial_iters`` iterations; a
    fraction that only converges slowly is kept (no stall). Fraction 0 is the
    previous layout and is always accepted once converged.

    All of it shares one ``while_loop`` of at most ``model.max_iters`` Newton
    iterations. Under ``vmap`` the batch rule ``_search_batch`` runs the
    robots still iterating after a few iterations in smaller buffers, with
    the same per-robot result. A solve that has not met the tolerance within that returns the
    previous shape (fraction 0, a stall); only if that fraction itself did
    not converge is the last iterate returned, with ``converged`` False, and
    the next ``solve`` carries on from it.

    Returns:
      frac: () float in [0, 1], the accepted fraction (piecewise constant in
        the inputs).
      theta: (N, 2) rad, the shape found (a warm start for ``equilibrium``).
      iterations: () int32, Newton iterations spent.
      converged: () bool, the returned shape meets the residual tolerance.
      residual: () float, N m, max |r| of the returned shape. It is the
        loop's own evaluation of that shape rather than a new one: with
        contact stiffness 2e4 N/m the float32 rounding of positions (~1e-8
        m) moves r by ~1e-5 N m between two evaluations of the same shape,
        the size of ``tol``.
    """
    return _search_v(model, grid, state, entry, base, tip_force)


@stall_search.defjvp
def _stall_search_jvp(primals, tangents):
    # The search is a root finder whose derivative ``equilibrium`` supplies
    # implicitly (``custom_root`` ignores the guess's tangent) and whose
    # fraction is piecewise constant, so its outputs carry no tangent: the
    # Newton loop is not differentiated (forward mode used to unroll it).
    del tangents
    out = stall_search(*primals)

    def zero(x):
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(x.shape, jax.dtypes.float0)

    return out, jax.tree_util.tree_map(zero, out)


def equilibrium(model: RobotModel, grid, lay: rod.Layout, theta: jax.Array,
                entry: jax.Array, entry_dir: jax.Array, tip_force: jax.Array):
    """Attach the implicit derivative of the root to ``theta`` (found by ``stall_search``).

    Args:
      lay: layout of the accepted actuation.
      theta: (N, 2) rad: the root (r(theta) ~ 0 on ``lay``).
      entry: (3,) m, entry_dir: (3,) unit, world frame.
      tip_force: (3,) N, world frame.
    Returns:
      theta (N, 2) rad, differentiable in the parameters through
      dtheta = -J^{-1} dr/dparams, and the problem closure.
    """
    prob = Problem(model, grid, entry, rod.base_frame(entry_dir), tip_force)

    def tangent_solve(lin, y):
        # custom_root's solution is theta itself, so the analytic chain
        # Jacobian at theta is J; its elimination, refined once against lin
        # (the exact linearisation of r, O(N)), solves J x = y without
        # materialising J (2N jvps) or calling LAPACK.
        ev = prob.eval(theta, lay)
        fac, x = jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                          ev.w, model.contact_stiffness).factor(0.0, y)
        return x + fac.solve(y - lin(x))

    def residual(t):
        return prob.eval(t, lay).r

    root = jax.lax.custom_root(residual, theta, lambda _, x0: x0, tangent_solve)
    return root, prob


def solve(model: RobotModel, grid: SDFGrid | ContactField, state: RobotState, entry: jax.Array,
          entry_dir: jax.Array, tip_force: jax.Array | None = None) -> RobotState:
    """Stage: quasi-static equilibrium for ``state.actuation``, warm started.

    The actuators stall (``stall_search``) where following the command would
    load the wall beyond ``model.force_limit``: the state's ``actuation`` is
    then the part of the command that was reached and ``stalled`` is set.

    Args:
      model: robot model.
      grid: the walls: the airway SDF (``airway.grid``; ``free_space_grid()``
        for no walls) or its ``contact_field`` (the same walls, looked up
        faster; what the env uses).
      state: state whose ``actuation`` was just commanded.
      entry: (3,) float, m, world: insertion point (the clamp).
      entry_dir: (3,) float, world: insertion direction (unit).
      tip_force: optional (3,) float, N, world: dead load at the tip.
    Returns:
      the state at equilibrium (or the previous shape with ``nonfinite`` set).
    """
    dt = state.theta.dtype
    tip_force = jnp.zeros(3, dt) if tip_force is None else jnp.asarray(tip_force, dt)
    entry, entry_dir = jnp.asarray(entry, dt), jnp.asarray(entry_dir, dt)
    chex.assert_shape([entry, entry_dir, tip_force], (3,))
    base = rod.base_frame(entry_dir)
    frac, theta0, it, done, residual = stall_search(model, grid, state, entry, base, tip_force)
    act = _lerp(state.solved_actuation, state.actuation, frac)
    lay = rod.layout(model, act)
    theta, prob = equilibrium(model, grid, lay, theta0, entry, entry_dir, tip_force)
    ev = prob.eval(theta, lay)
    kin, phi = ev.kin, ev.phi
    finite = (jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(kin.nodes))
              & jnp.all(jnp.isfinite(ev.r)))
    new = state.replace(
        actuation=act,
        solved_actuation=act,
        theta=theta,
        rest=lay.rest,
        arc=lay.arc,
        nodes=kin.nodes,
        tip_frame=kin.frames[-1],
        contact_force=contact_forces(phi, model.contact_stiffness),
        penetration=jnp.maximum(jnp.max(phi), 0.0),
        residual=residual,
        iterations=it,
        converged=finite & done,
        nonfinite=~finite,
        stalled=frac < 1.0,
    )
    old = state.replace(actuation=state.solved_actuation, nonfinite=jnp.array(True),
                        converged=jnp.array(False), stalled=jnp.array(True))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
