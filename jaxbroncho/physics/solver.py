"""Quasi-static equilibrium of the rod with wall contact.

Equilibrium is the root of the joint-torque residual (N, 2), N m:

  r(theta) = k (theta - rest)                         bending (``rod.layout``)
           + A^T sum_{m past j} (p_m - x_j) x W_m     load moments about joint j

with W_m = k_c max(phi_m, 0) n_m the wall's penalty force on sample m
(reversed) and W_tip -= F for an optional dead tip load F. It is solved by
damped Newton with the exact analytic Jacobian: the bending diagonal, the
contact term sum_m J_m^T C_m J_m with C_m = dW_m/dp (the stencil's exact
depth gradient and normal derivative, so not symmetric) from 3x3 suffix
sums along the chain, and the geometric stiffness of the loads in closed
form A_a^T (S_b - tr S_b I) A_b for joints a <= b; both are rank 9 above and
below the diagonal, so the matrix is two (2N, 9) x (9, 2N) products. A
Marquardt damping (mu diag, adapted per iteration) handles indefinite
Jacobians (buckling); the system is solved by LU. Steps are capped per joint
and taken by a two-point line search (the full step, and the step to just
past the first new contact, or 0.2): the longer that lowers the total
potential energy (Armijo), else the one that lowers |r|^2 most; iterations
stop when max |r| < tol + rtol * L sum|W| + k_c eps |p| L sqrt(n_touching)
(the float32 rounding floor, ``_Problem.tolerance``).

``stall_search`` wraps Newton in a continuation on the actuation that models
force-limited actuators: the commanded change is solved from a warm start
linearised at the previous shape, and a part whose converged shape loads
the wall beyond ``force_limit`` is cut back to 1/2, 1/4 or none of it, so
the wall is never loaded beyond the limit and deep penetrations cannot
build up. The evaluation of
the accepted line-search point is the next iteration's, so an iteration
costs one Jacobian and two residual evaluations. Under ``vmap`` the search
has its own batch rule (``_search_batch``): after the first iterations only
the robots still iterating go on, compacted into smaller buffers, so the
batch no longer pays the slowest robot's iteration count on every lane.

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

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import rod
from jaxbroncho.physics.actuation import Actuation
from jaxbroncho.physics.config import RobotModel
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import contact_forces, gaps

_ALPHAS = (1.0, 0.2)  # line search: full step; the last is replaced by a contact onset
_FRACTIONS = (1.0, 0.5, 0.25, 0.0)  # stall search: tried parts of an actuation change
_EARLY_OVER = 4.0  # stall search: reject a trial whose iterate exceeds this x the limit
_MU_MIN, _MU_START, _MU_MAX = 1e-4, 1e-2, 1e4  # Marquardt damping (relative to the diagonal)


def _suffix(x):
    """Sum over elements j..N-1 for each j (axis 0)."""
    return jnp.flip(jnp.cumsum(jnp.flip(x, 0), axis=0), 0)


def _loads(phi, normal, kc, tip_force):
    """(M, 3) N: minus the external force on each sample; the tip load is on the last."""
    w = (kc * jnp.maximum(phi, 0.0))[:, None] * normal
    return w.at[-1].add(-tip_force)


def _residual(theta, lay, kin, w):
    """(N, 2) N m: joint-torque imbalance."""
    n = theta.shape[0]
    p = kin.samples.reshape(n, 2, 3)
    wm = w.reshape(n, 2, 3)
    mom = _suffix(jnp.sum(jnp.cross(p, wm), axis=1))
    frc = _suffix(jnp.sum(wm, axis=1))
    torque = mom - jnp.cross(kin.nodes[:-1], frc)
    return lay.stiffness[:, None] * (theta - lay.rest) + jnp.einsum("jip,ji->jp", kin.axes, torque)


def _skew_rows(v):
    """(..., 3) -> (..., 3, 3) cross-product matrices, [v]x u = v x u."""
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack([
        jnp.stack([z, -v[..., 2], v[..., 1]], -1),
        jnp.stack([v[..., 2], z, -v[..., 0]], -1),
        jnp.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def _t(a):
    return jnp.swapaxes(a, -1, -2)


@struct.dataclass
class _Chain:
    """dr/dtheta (2N, 2N) of the serial chain from per-joint generators.

    Block (j, k) (2 x 2; joints j, k) is gn[j] + geo[j] for j == k,
    up_l[j]^T up_r[k] for j < k and lo_l[j]^T lo_r[k] for j > k; the
    generators are (N, 9, 2): six rows for the contact term, three for the
    geometric stiffness, so the whole matrix is two (2N, 9) x (9, 2N)
    products. gn (N, 2, 2) is the diagonal of the bending and contact part
    (whose diagonal scales the Marquardt damping), geo (N, 2, 2) that of the
    geometric part.
    """

    gn: jax.Array
    geo: jax.Array
    up_l: jax.Array
    up_r: jax.Array
    lo_l: jax.Array
    lo_r: jax.Array

    def matrix(self):
        """(2N, 2N) the matrix, row and column (joint, angle)."""
        n, r = self.up_l.shape[:2]

        def rows(t):  # (N, r, 2) -> (2N, r)
            return jnp.swapaxes(t, 1, 2).reshape(2 * n, r)

        up = rows(self.up_l) @ rows(self.up_r).T
        lo = rows(self.lo_l) @ rows(self.lo_r).T
        blocks = jnp.tile((self.gn + self.geo).reshape(2 * n, 2), (1, n))
        ja = jnp.repeat(jnp.arange(n), 2)
        return jnp.where(ja[:, None] < ja[None, :], up,
                         jnp.where(ja[:, None] > ja[None, :], lo, blocks))

    def damped(self, mu):
        """(2N, 2N) the matrix plus mu |diag(gn)| on its diagonal (Marquardt)."""
        dg = jnp.abs(jnp.diagonal(self.gn, axis1=-2, axis2=-1)).reshape(-1)
        return self.matrix() + jnp.diag(mu * dg)


def _jacobian(lay, kin, touching, phi, normal, dwall, w, kc) -> _Chain:
    """dr/dtheta as a ``_Chain``: contact (with bending) and geometric stiffness.

    The contact part is bending + sum_m J_m^T C_m J_m with J_m = dp_m/dtheta
    and C_m = d(k phi^+ n)/dp = k [phi_m > 0] n_m dphi_m^T + k phi_m^+ dn_m
    (exact for the stencil, so not symmetric). Joint j moves sample m (on
    element e_m >= j) by J_mj = ([x_j]x - [p_m]x) A_j, so block (j, k) only
    needs 3x3 suffix sums, over the elements past b = max(j, k), of C,
    C [p]x, C^T [p]x and [p]x^T C [p]x: rank-6 generators per joint, no
    (M, 2N, 3) tensor. The geometric part is the closed form
    A_a^T (S_b - tr S_b I) A_b for a < b (rank 3), its transpose below.

    Args:
      touching: (M,) bool, the samples whose normal stiffness counts
        (phi > 0 for the exact Jacobian).
      dwall: (dn (M, 3, 3) 1/m, dphi (M, 3)) from ``wall.gaps``.
    """
    dn, dphi = dwall
    n = lay.h.shape[0]
    x = kin.nodes[:-1]
    axes = kin.axes  # (N, 3, 2)
    act = touching.astype(phi.dtype) * kc
    c = (act[:, None, None] * normal[:, :, None] * dphi[:, None, :]
         + (kc * jnp.maximum(phi, 0.0))[:, None, None] * dn)  # (M, 3, 3)
    pm = _skew_rows(kin.samples)
    cp = c @ pm
    s0, s1, s1b, s2 = (_suffix(t.reshape(n, 2, 3, 3).sum(1))
                       for t in (c, cp, _t(c) @ pm, _t(pm) @ cp))
    xk = _skew_rows(x)
    lj = xk @ axes
    # j <= k (b = k): A_j^T [X_j^T S0 X_k - X_j^T S1 - S1b^T X_k + S2]_k A_k.
    upper_l = jnp.concatenate([lj, axes], axis=1)
    upper_r = jnp.concatenate([(s0 @ xk - s1) @ axes, (s2 - _t(s1b) @ xk) @ axes], axis=1)
    # j > k (b = j): the same sum with the S of joint j on the left.
    lower_l = jnp.concatenate([_t(s0) @ lj - s1b @ axes, _t(s2) @ axes - _t(s1) @ lj], axis=1)
    lower_r = upper_l
    gn = (lay.stiffness[:, None, None] * jnp.eye(2, dtype=phi.dtype)
          + _t(upper_l) @ upper_r)

    pw = (kin.samples[:, :, None] * w[:, None, :]).reshape(n, 2, 3, 3).sum(1)
    fw = w.reshape(n, 2, 3).sum(1)
    s = _suffix(pw) - x[:, :, None] * _suffix(fw)[:, None, :]  # (N, 3, 3)
    q = s - jnp.trace(s, axis1=1, axis2=2)[:, None, None] * jnp.eye(3, dtype=s.dtype)
    qa = q @ axes  # A_a^T Q_b A_b = axes_a^T qa_b
    geo = 0.5 * (_t(axes) @ qa + _t(qa) @ axes)
    return _Chain(gn=gn, geo=geo,
                  up_l=jnp.concatenate([upper_l, axes], axis=1),
                  up_r=jnp.concatenate([upper_r, qa], axis=1),
                  lo_l=jnp.concatenate([lower_l, qa], axis=1),
                  lo_r=jnp.concatenate([lower_r, axes], axis=1))


@struct.dataclass
class _Eval:
    """Everything one residual evaluation at (theta, layout) produces.

    kin: ``rod.Kinematics``; phi (M,) m; normal (M, 3); dn (M, 3, 3) 1/m;
    dphi (M, 3); w (M, 3) N (``_loads``); r (N, 2) N m (``_residual``).
    """

    kin: rod.Kinematics
    phi: jax.Array
    normal: jax.Array
    dn: jax.Array
    dphi: jax.Array
    w: jax.Array
    r: jax.Array


def _select(c, a, b):
    """Pytree ``where``: a where the () bool c holds, else b."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


class _Problem:
    """One solve's fixed data (a plain closure inside one trace, not a pytree)."""

    def __init__(self, model, grid, entry, base, tip_force):
        self.model, self.grid = model, grid
        self.entry, self.base, self.tip_force = entry, base, tip_force

    def eval(self, theta, lay) -> _Eval:
        k = rod.forward(theta, lay.h, self.entry, self.base)
        phi, normal, dn, dphi = gaps(self.grid, k.samples, lay.radius)
        w = _loads(phi, normal, self.model.contact_stiffness, self.tip_force)
        return _Eval(k, phi, normal, dn, dphi, w, _residual(theta, lay, k, w))

    def energy(self, theta, lay, ev):
        """() J: bending + contact penalty + tip-load potential energy."""
        kc = self.model.contact_stiffness
        bend = 0.5 * jnp.sum(lay.stiffness[:, None] * (theta - lay.rest) ** 2)
        return (bend + 0.5 * kc * jnp.sum(jnp.maximum(ev.phi, 0.0) ** 2)
                - jnp.dot(self.tip_force, ev.kin.nodes[-1]))

    def tolerance(self, lay, ev):
        """() N m: the residual's rounding floor, tol + rtol L sum_m |W_m| + k_c eps |p| L sqrt(n).

        The second term is the rounding of the load moments themselves; the
        third that of the contact forces: a sample's position is only known
        to eps |p| (float32 eps 1.2e-7, |p| ~ 0.13 m in world coordinates:
        ~1.5e-8 m), so its penalty force to k_c eps |p| (3e-4 N) and its
        moment to L times that, summed over the n touching samples as random
        errors. Without it a robot leaning on the wall at one sample could
        stall at max |r| ~ 2e-5 N m, where no step lowers the energy or |r|
        in float32, and run out of iterations one ulp from equilibrium.
        """
        w, kc = ev.w, self.model.contact_stiffness
        length = lay.arc[-1]
        scale = length * jnp.sum(jnp.sqrt(jnp.sum(w * w, axis=-1)))
        touching = jnp.sum((ev.phi > 0.0).astype(w.dtype))
        position = jnp.finfo(w.dtype).eps * jnp.max(jnp.abs(ev.kin.samples))
        floor = kc * position * length * jnp.sqrt(touching)
        return self.model.tol + self.model.rtol * scale + floor

    def converged(self, lay, ev):
        """(() bool residual under tolerance, () max |r| N m, () largest contact force N)."""
        res = jnp.max(jnp.abs(ev.r))
        fmax = jnp.max(self.model.contact_stiffness * jnp.maximum(ev.phi, 0.0))
        return res <= self.tolerance(lay, ev), res, fmax

    def direction(self, theta, lay, ev, mu):
        """(N, 2) rad: the Levenberg-Marquardt-damped Newton step, capped per joint."""
        model = self.model
        ch = _jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                       ev.w, model.contact_stiffness)
        d = jnp.linalg.solve(ch.damped(mu), -ev.r.reshape(-1)).reshape(theta.shape)
        d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
        big = jnp.max(jnp.abs(d))
        return d * jnp.minimum(1.0, model.max_rotation / jnp.maximum(big, 1e-30))

    def line_search(self, theta, lay, ev, d, mu, restart, restart_lay, do_restart):
        """Take the step d by a two-point line search, or restart.

        Returns (theta', its ``_Eval``, next damping). The longest step that
        lowers the potential energy (Armijo) is taken, else the one that lowers
        |r|^2 most; if none does, theta stays and the damping grows tenfold.
        Where ``do_restart`` (() bool) holds, theta' is ``restart`` (N, 2) on
        ``restart_lay`` instead: it takes the first trial's evaluation, since
        under vmap every evaluation is paid for anyway.
        """
        # The last trial is the step to just past the first wall contact the
        # linearised step would make (a free sample's stiffness is not in
        # the Jacobian, so a full step drives it through the wall); without
        # one it is the shortest of _ALPHAS.
        rise = _predicted_gap(ev.kin, ev.phi, ev.dphi, d) - ev.phi
        hits = (ev.phi <= 0.0) & (ev.phi + rise > 0.0)
        onset = jnp.min(jnp.where(hits, -ev.phi / jnp.where(hits, rise, 1.0), 1.0))
        a_last = jnp.where(jnp.any(hits), jnp.clip(1.1 * onset, 0.01, 1.0), _ALPHAS[-1])
        alphas = jnp.asarray(_ALPHAS[:-1], theta.dtype)
        alphas = jnp.concatenate([alphas, a_last[None].astype(theta.dtype)])
        trials = [theta + alphas[i] * d for i in range(len(_ALPHAS))]
        first = jnp.where(do_restart, restart, trials[0])
        evals = ([self.eval(first, _select(do_restart, restart_lay, lay))]
                 + [self.eval(t, lay) for t in trials[1:]])
        restart_ev = evals[0]
        merits = jnp.stack([jnp.sum(e.r ** 2) for e in evals])
        energies = jnp.stack([self.energy(t, lay, e) for t, e in zip(trials, evals, strict=True)])
        # Penalty contact makes r only C0, so |r|^2 can rise along a good
        # Newton step that closes a contact; the energy is C1 and falls along
        # any descent step. Take the longest step that lowers the energy
        # (Armijo), else the best step that lowers |r|^2 (the energy stops
        # resolving changes in float32 close to the root).
        rv = ev.r.reshape(-1)
        e0 = self.energy(theta, lay, ev)
        slope = jnp.sum(rv * d.reshape(-1))
        armijo = (energies <= e0 + 1e-4 * alphas * slope) & (slope < 0)
        by_merit = jnp.argmin(merits)
        longest = jnp.argmax(jnp.where(armijo, alphas, -1.0))
        pick = jnp.where(jnp.any(armijo), longest, by_merit)
        accept = jnp.any(armijo) | (merits[by_merit] < jnp.sum(rv * rv))
        new_theta, new_ev = trials[-1], evals[-1]
        for i in range(len(_ALPHAS) - 2, -1, -1):
            new_theta = jnp.where(pick == i, trials[i], new_theta)
            new_ev = _select(pick == i, evals[i], new_ev)
        mu_next = jnp.where(accept, jnp.where(pick == 0, mu * 0.1, mu), mu * 10.0)
        theta_next = jnp.where(do_restart, restart, jnp.where(accept, new_theta, theta))
        ev_next = _select(do_restart, restart_ev, _select(accept, new_ev, ev))
        mu_next = jnp.where(do_restart, _MU_START, jnp.clip(mu_next, _MU_MIN, _MU_MAX))
        return theta_next, ev_next, mu_next.astype(mu.dtype)


def _predicted_gap(kin, phi, dphi, d):
    """(M,) m: phi after the step d, linearised: phi + dphi . dp_m(d).

    Joint j turns everything past it about the world axis w_j = A_j d_j
    through x_j, so sample m on element e moves by
    (sum_{j<=e} w_j) x p_m - sum_{j<=e} w_j x x_j (prefix sums, O(N)).
    """
    om = jnp.einsum("jip,jp->ji", kin.axes, d)
    big = jnp.repeat(jnp.cumsum(om, 0), 2, axis=0)
    gam = jnp.repeat(jnp.cumsum(jnp.cross(om, kin.nodes[:-1]), 0), 2, axis=0)
    dp = jnp.cross(big, kin.samples) - gam
    return phi + jnp.sum(dphi * dp, axis=-1)


def _lerp(a: Actuation, b: Actuation, t) -> Actuation:
    return Actuation.from_vector(a.vector + t * (b.vector - a.vector))


@struct.dataclass
class _Search:
    """One robot's fixed data of a stall search (see ``stall_search``).

    entry (3,) m, base (3, 3), tip_force (3,) N: the ``_Problem``; prev, cmd:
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
    """The Newton loop's carry: theta (N, 2), its ``_Eval``, stall trial k,
    iterations in this trial it, in all total, damping mu, done."""

    theta: jax.Array
    ev: _Eval
    k: jax.Array
    it: jax.Array
    total: jax.Array
    mu: jax.Array
    done: jax.Array


def _lay_of(model, s: _Search, k):
    return rod.layout(model, _lerp(s.prev, s.cmd, jnp.asarray(_FRACTIONS, s.theta.dtype)[k]))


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
    prob = _Problem(model, grid, entry, base, tip_force)
    # Warm start from the move linearised at the previous shape: along the
    # move (t in [0, 1]), theta(t) ~ theta_prev + t v with J v = -dr/dt and
    # phi_m(t) ~ phi_m + t (dphi_m/dt + dphi_m . dp_m(v)) (``_predicted_gap``).
    # Pass 1 uses the contacts of the previous shape; pass 2 also counts as
    # touching the samples pass 1 sees closing their gap. (Starting the
    # search at the fraction this predicts to reach the force limit was too
    # pessimistic: the rod slides along the wall, which the linearisation
    # misses, and 35-40% of explorer commands stalled at 0.1-0.2 N.)
    lay_prev = rod.layout(model, prev)

    def at(t):
        return prob.eval(state.theta, rod.layout(model, _lerp(prev, cmd, t)))

    ev_p, ev_t = jax.jvp(at, (jnp.zeros((), dt),), (jnp.ones((), dt),))

    def rate(active):
        ch = _jacobian(lay_prev, ev_p.kin, active, ev_p.phi, ev_p.normal,
                       (ev_p.dn, ev_p.dphi), ev_p.w, kc)
        v = jnp.linalg.solve(ch.damped(_MU_MIN), -ev_t.r.reshape(-1)).reshape(
            state.theta.shape)
        v = jnp.where(jnp.all(jnp.isfinite(v)), v, 0.0)
        return v, _predicted_gap(ev_p.kin, ev_t.phi, ev_p.dphi, v)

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
                       mu=jnp.asarray(_MU_START, dt), done=conv0 & (fmax0 <= limit))


def _search_iterate(model, grid, s: _Search, c: _Iterate, budget: int) -> _Iterate:
    """Newton iterations of the stall search until done or ``total`` reaches budget.

    A robot's iterates depend on its own data only, so stopping at a budget
    and carrying on later (``_search_batch``) repeats the same sequence.
    """
    prob = _Problem(model, grid, s.entry, s.base, s.tip_force)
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
        ev_next = _select(accept, c.ev, ev_s)
        lay_n = _select(reject, lay_next, lay)
        conv_n, _, fmax_n = prob.converged(lay_n, ev_next)
        done = conv_n & ((fmax_n <= limit) | (k_next == last))
        return _Iterate(theta=theta_next, ev=ev_next, k=k_next,
                        it=jnp.where(reject, 0, c.it + 1),
                        total=c.total + (~accept).astype(jnp.int32), mu=mu_next, done=done)

    return jax.lax.while_loop(cond, body, c)


def _search_result(model, s: _Search, c: _Iterate):
    """``stall_search``'s outputs from the final iterate."""
    last = len(_FRACTIONS) - 1
    prob = _Problem(model, None, s.entry, s.base, s.tip_force)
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
    (``_predicted_gap``) and the linear solution is the warm start (better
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
    prob = _Problem(model, grid, entry, rod.base_frame(entry_dir), tip_force)
    shape = theta.shape

    def tangent_solve(lin, y):
        # lin is linear: materialise it once (the exact Jacobian of r).
        eye = jnp.eye(y.size, dtype=y.dtype).reshape(-1, *shape)
        mat = jax.vmap(lin)(eye).reshape(y.size, y.size).T
        return jnp.linalg.solve(mat, y.reshape(-1)).reshape(shape)

    def residual(t):
        return prob.eval(t, lay).r

    root = jax.lax.custom_root(residual, theta, lambda _, x0: x0, tangent_solve)
    return root, prob


def solve(model: RobotModel, grid: SDFGrid, state: RobotState, entry: jax.Array,
          entry_dir: jax.Array, tip_force: jax.Array | None = None) -> RobotState:
    """Stage: quasi-static equilibrium for ``state.actuation``, warm started.

    The actuators stall (``stall_search``) where following the command would
    load the wall beyond ``model.force_limit``: the state's ``actuation`` is
    then the part of the command that was reached and ``stalled`` is set.

    Args:
      model: robot model.
      grid: airway SDF (``airway.grid``; ``free_space_grid()`` for no walls).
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
