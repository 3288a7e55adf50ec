"""Quasi-static equilibrium of the rod with wall contact.

Equilibrium is the root of the joint-torque residual (N, 2), N m:

  r(theta) = k (theta - rest)                         bending (``rod.layout``)
           + A^T sum_{m past j} (p_m - x_j) x W_m     load moments about joint j

with W_m = k_c max(phi_m, 0) n_m the wall's penalty force on sample m
(reversed) and W_tip -= F for an optional dead tip load F. It is solved by
damped Newton with the exact analytic Jacobian: the bending diagonal, the
contact term sum_m J_m^T C_m J_m with C_m = dW_m/dp (the stencil's exact
depth gradient and normal derivative, so not symmetric) assembled in O(N^2)
from 3x3 suffix sums along the chain, and the geometric stiffness of the
loads in closed form A_a^T (S_b - tr S_b I) A_b for joints a <= b. A
Marquardt damping (mu diag, adapted per iteration) handles indefinite
Jacobians (buckling); the system is solved by LU. Steps are capped per joint
and taken by a three-point line search: the longest that lowers the total
potential energy (Armijo), else the one that lowers |r|^2 most; iterations
stop when max |r| < tol + rtol * L sum|W|.

``stall_search`` wraps Newton in a continuation on the actuation that models
force-limited actuators: a command that would load the wall beyond
``force_limit`` is cut back to 1/2, 1/4 or none of the change, so the wall
is never loaded beyond the limit and deep penetrations cannot build up. A
solve that runs out of iterations under the limit is kept unconverged and
finished by the next one (warm start).

The solution is differentiated implicitly (``jax.lax.custom_root``): the
tangent solves J dtheta = -dr/dparams with the exact Jacobian of r at the
accepted actuation, so gradients flow from actuation, material and the wall
to the shape without unrolling the iterations (the accepted fraction is
piecewise constant). A non-finite result is rejected: the state keeps its
last finite shape and actuation and sets ``nonfinite``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import rod
from jaxbroncho.physics.actuation import Actuation
from jaxbroncho.physics.config import RobotModel
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import contact_forces, gaps

_ALPHAS = (1.0, 0.2, 0.04)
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


def _chain_gram(upper_l, upper_r, lower_l, lower_r):
    """(2N, 2N) matrix of a serial chain from per-joint factors.

    Entry ((j,p), (k,q)) is upper_l[j][:, p] . upper_r[k][:, q] for j <= k
    and lower_l[j][:, p] . lower_r[k][:, q] for j > k (all (N, 6, 2)).
    """
    n = upper_l.shape[0]

    def rows(t):
        return jnp.transpose(t, (0, 2, 1)).reshape(2 * n, 6)

    up = rows(upper_l) @ rows(upper_r).T
    lo = rows(lower_l) @ rows(lower_r).T
    ja = jnp.repeat(jnp.arange(n), 2)
    return jnp.where(ja[:, None] <= ja[None, :], up, lo)


def _jacobian(lay, kin, phi, normal, dwall, w, kc):
    """Contact (2N, 2N) and geometric-stiffness (2N, 2N) parts of dr/dtheta.

    The contact part is bending + sum_m J_m^T C_m J_m with J_m = dp_m/dtheta
    and C_m = d(k phi^+ n)/dp = k [phi_m > 0] n_m dphi_m^T + k phi_m^+ dn_m
    (exact for the stencil, so not symmetric). Joint j moves sample m (on
    element e_m >= j) by J_mj = ([x_j]x - [p_m]x) A_j, so block (j, k) only
    needs 3x3 suffix sums, over the elements past b = max(j, k), of C,
    C [p]x, C^T [p]x and [p]x^T C [p]x: O(N^2), no (M, 2N, 3) tensor. The
    geometric part is the closed form A_a^T (S_b - tr S_b I) A_b.

    Args:
      dwall: (dn (M, 3, 3) 1/m, dphi (M, 3)) from ``wall.gaps``.
    """
    dn, dphi = dwall
    n = lay.h.shape[0]
    x = kin.nodes[:-1]
    axes = kin.axes  # (N, 3, 2)
    act = (phi > 0.0).astype(phi.dtype) * kc
    c = (act[:, None, None] * normal[:, :, None] * dphi[:, None, :]
         + (kc * jnp.maximum(phi, 0.0))[:, None, None] * dn)  # (M, 3, 3)
    ct = jnp.swapaxes(c, -1, -2)
    pm = _skew_rows(kin.samples)
    cp = c @ pm
    s0, s1, s1b, s2 = (_suffix(t.reshape(n, 2, 3, 3).sum(1))
                       for t in (c, cp, ct @ pm, jnp.swapaxes(pm, -1, -2) @ cp))
    t = jnp.swapaxes
    xk = _skew_rows(x)
    lj = xk @ axes
    # j <= k (b = k): A_j^T [X_j^T S0 X_k - X_j^T S1 - S1b^T X_k + S2]_k A_k.
    upper_l = jnp.concatenate([lj, axes], axis=1)
    upper_r = jnp.concatenate([(s0 @ xk - s1) @ axes, (s2 - t(s1b, -1, -2) @ xk) @ axes], axis=1)
    # j > k (b = j): the same sum with the S of joint j on the left.
    lower_l = jnp.concatenate([t(s0, -1, -2) @ lj - s1b @ axes,
                               t(s2, -1, -2) @ axes - t(s1, -1, -2) @ lj], axis=1)
    lower_r = jnp.concatenate([lj, axes], axis=1)
    h_gn = jnp.diag(jnp.repeat(lay.stiffness, 2)) + _chain_gram(upper_l, upper_r,
                                                                lower_l, lower_r)

    pw = jnp.einsum("mi,mj->mij", kin.samples, w).reshape(n, 2, 3, 3).sum(1)
    fw = w.reshape(n, 2, 3).sum(1)
    s = _suffix(pw) - jnp.einsum("ji,jk->jik", x, _suffix(fw))  # (N, 3, 3)
    q = s - jnp.trace(s, axis1=1, axis2=2)[:, None, None] * jnp.eye(3, dtype=s.dtype)
    a2 = jnp.transpose(axes, (1, 0, 2)).reshape(3, 2 * n)  # column (j, p)
    qa = jnp.transpose(jnp.einsum("bij,bjq->biq", q, axes), (1, 0, 2)).reshape(3, 2 * n)
    uq = a2.T @ qa  # uq[(a,p), (b,q)] = A_a^T S_b A_b
    ja = jnp.repeat(jnp.arange(n), 2)
    geo = jnp.where(ja[:, None] < ja[None, :], uq,
                    jnp.where(ja[:, None] > ja[None, :], uq.T, 0.5 * (uq + uq.T)))
    return h_gn, geo


class _Problem:
    """One solve's fixed data (a plain closure inside one trace, not a pytree)."""

    def __init__(self, model, grid, lay, entry, base, tip_force):
        self.model, self.grid, self.lay = model, grid, lay
        self.entry, self.base, self.tip_force = entry, base, tip_force

    def kin(self, theta):
        return rod.forward(theta, self.lay.h, self.entry, self.base)

    def _eval(self, theta):
        k = self.kin(theta)
        phi, normal, dn, dphi = gaps(self.grid, k.samples, self.lay.radius)
        w = _loads(phi, normal, self.model.contact_stiffness, self.tip_force)
        return k, phi, normal, (dn, dphi), w, _residual(theta, self.lay, k, w)

    def energy(self, theta, kin, phi):
        """() J: bending + contact penalty + tip-load potential energy."""
        lay, kc = self.lay, self.model.contact_stiffness
        bend = 0.5 * jnp.sum(lay.stiffness[:, None] * (theta - lay.rest) ** 2)
        return (bend + 0.5 * kc * jnp.sum(jnp.maximum(phi, 0.0) ** 2)
                - jnp.dot(self.tip_force, kin.nodes[-1]))

    def residual(self, theta):
        return self._eval(theta)[-1]

    def tolerance(self, w):
        """() N m: tol + rtol * L * sum_m |W_m| (the residual's rounding floor)."""
        scale = self.lay.arc[-1] * jnp.sum(jnp.sqrt(jnp.sum(w * w, axis=-1)))
        return self.model.tol + self.model.rtol * scale

    def newton_step(self, theta, mu):
        """One Levenberg-Marquardt-damped Newton step.

        Returns (new theta, converged at theta, next damping, () largest
        contact force at theta in N, () max |r| at theta in N m). A step is taken only if it lowers
        |r|^2; otherwise the damping grows tenfold.
        """
        model = self.model
        k, phi, normal, dn, w, r = self._eval(theta)
        res = jnp.max(jnp.abs(r))
        done = res <= self.tolerance(w)
        h_gn, geo = _jacobian(self.lay, k, phi, normal, dn, w, model.contact_stiffness)
        diag = jnp.abs(jnp.diag(h_gn))
        mat = h_gn + geo + jnp.diag(mu * diag)
        rv = r.reshape(-1)
        d = jnp.linalg.solve(mat, -rv).reshape(theta.shape)
        ok = jnp.all(jnp.isfinite(d))
        d = jnp.where(ok, d, 0.0)
        big = jnp.max(jnp.abs(d))
        d = d * jnp.minimum(1.0, model.max_rotation / jnp.maximum(big, 1e-30))
        trials = [self._eval(theta + a * d) for a in _ALPHAS]
        merits = jnp.stack([jnp.sum(t[-1] ** 2) for t in trials])
        energies = jnp.stack([self.energy(theta + a * d, t[0], t[1])
                              for a, t in zip(_ALPHAS, trials, strict=True)])
        # Penalty contact makes r only C0, so |r|^2 can rise along a good
        # Newton step that closes a contact; the energy is C1 and falls along
        # any descent step. Take the longest step that lowers the energy
        # (Armijo), else the best step that lowers |r|^2 (the energy stops
        # resolving changes in float32 close to the root).
        e0 = self.energy(theta, k, phi)
        slope = jnp.sum(rv * d.reshape(-1))
        alphas = jnp.asarray(_ALPHAS, theta.dtype)
        armijo = (energies <= e0 + 1e-4 * alphas * slope) & (slope < 0)
        by_merit = jnp.argmin(merits)
        pick = jnp.where(jnp.any(armijo), jnp.argmax(armijo), by_merit)
        alpha = alphas[pick]
        accept = ok & (jnp.any(armijo) | (merits[by_merit] < jnp.sum(rv * rv))) & ~done
        mu_next = jnp.where(accept, jnp.where(pick == 0, mu * 0.1, mu), mu * 10.0)
        mu_next = jnp.clip(mu_next, _MU_MIN, _MU_MAX)
        fmax = jnp.max(model.contact_stiffness * jnp.maximum(phi, 0.0))
        return jnp.where(accept, theta + alpha * d, theta), done, mu_next, fmax, res

    def newton(self, theta0):
        """Iterate to the tolerance: (theta, () int32 iterations that moved the rod)."""

        def cond(c):
            _, it, done, _ = c
            return (it < self.model.max_iters) & ~done

        def body(c):
            theta, it, _, mu = c
            new, done, mu, _, _ = self.newton_step(theta, mu)
            return new, it + (~done).astype(jnp.int32), done, mu

        dt = theta0.dtype
        init = (theta0, jnp.int32(0), jnp.array(False), jnp.asarray(_MU_START, dt))
        theta, it, _, _ = jax.lax.while_loop(cond, body, init)
        return theta, it


def _lerp(a: Actuation, b: Actuation, t) -> Actuation:
    return Actuation.from_vector(a.vector + t * (b.vector - a.vector))


def stall_search(model: RobotModel, grid: SDFGrid, state: RobotState, entry: jax.Array,
                 base: jax.Array, tip_force: jax.Array):
    """Largest admissible fraction of the commanded actuation change, and its shape.

    The feeder is force limited and the tendons are tension limited, so a
    robot that is blocked by the wall stalls instead of loading it without
    bound. Modelled as continuation with backtracking on the actuation: the
    move from ``state.solved_actuation`` to ``state.actuation`` is tried at
    the fractions ``_FRACTIONS`` (1, 1/2, 1/4, 0) in turn; a fraction is
    rejected when the largest contact force exceeds max(``model.force_limit``,
    the force the robot already holds) at its root, or four times that after
    ``model.trial_iters`` Newton iterations, and accepted when Newton
    converges under the limit. Slow convergence alone is no stall: when the
    budget of ``model.max_iters`` Newton iterations (all trials together,
    one ``while_loop``) runs out on an iterate under the limit, that iterate
    is kept unconverged and the next solve starts from it. Fraction 0 is the
    previous shape and is always accepted.

    Returns:
      frac: () float in [0, 1], the accepted fraction (piecewise constant in
        the inputs).
      theta: (N, 2) rad, the shape found (a warm start for ``equilibrium``).
      iterations: () int32, Newton iterations spent.
      converged: () bool, the accepted shape met the tolerance.
      residual: () float, N m, max |r| of the last shape evaluated (the
        accepted one when ``converged``). It is returned rather than
        re-evaluated: with contact stiffness 2e4 N/m the float32 rounding of
        positions (~1e-8 m) moves r by ~1e-5 N m between two evaluations of
        the same shape, the size of ``tol``.
    """
    dt = state.theta.dtype
    prev, cmd = state.solved_actuation, state.actuation
    fracs = jnp.asarray(_FRACTIONS, dt)
    last = len(_FRACTIONS) - 1
    limit = jnp.maximum(model.force_limit, jnp.max(state.contact_force))

    def problem(k):
        lay = rod.layout(model, _lerp(prev, cmd, fracs[k]))
        return lay, _Problem(model, grid, lay, entry, base, tip_force)

    def guess(k):
        # Fraction 0 is the previous layout: start exactly at the previous
        # shape (remapping it would add rounding that can exceed tol).
        lay, _ = problem(k)
        return jnp.where(fracs[k] == 0.0, state.theta,
                         rod.remap(state.theta, state.rest, state.arc, lay))

    def cond(c):
        _, _, _, total, _, stop, _, _ = c
        return (total < model.max_iters) & ~stop

    def body(c):
        theta, k, it, total, mu, _, _, _ = c
        _, prob = problem(k)
        new, conv, mu, fmax, res = prob.newton_step(theta, mu)
        under = (fmax <= limit) | (k == last)
        # This is the budget's last iteration, or the one before, which is kept
        # for confirming fraction 0 (no move) if the wall is loaded too far.
        out_of_budget = total + 2 >= model.max_iters
        # A slow solve is no stall: an iterate under the force limit when the
        # budget runs out is kept, unconverged, and the next solve goes on
        # from it (warm start); ``converged`` and ``residual`` say so.
        accept = under & (conv | out_of_budget)
        # A trial that loads the wall past the limit at its root stalls; so
        # does one whose iterate is still far past it after ``trial_iters``
        # iterations (early iterates of a move into the wall overshoot the
        # root's force, so a moderate excess is no reason to give up).
        over = (fmax > limit) & (conv | ((it + 1 >= model.trial_iters)
                                         & (fmax > _EARLY_OVER * limit)))
        reject = ~accept & (k < last) & (over | out_of_budget)
        k_next = jnp.where(reject & out_of_budget, last, jnp.where(reject, k + 1, k))
        # (On acceptance ``new`` is ``theta`` when converged, else one more step.)
        theta_next = jnp.where(reject, guess(k_next), new)
        mu_next = jnp.where(reject, jnp.asarray(_MU_START, dt), mu)
        it_next = jnp.where(reject, 0, it + 1)
        return (theta_next, k_next, it_next, total + (~accept | ~conv).astype(jnp.int32),
                mu_next, accept, accept & conv, res)

    init = (guess(0), jnp.int32(0), jnp.int32(0), jnp.int32(0), jnp.asarray(_MU_START, dt),
            jnp.array(False), jnp.array(False), jnp.asarray(jnp.inf, dt))
    theta, k, _, total, _, _, conv, res = jax.lax.while_loop(cond, body, init)
    return fracs[k], theta, total, conv, res


def equilibrium(model: RobotModel, grid: SDFGrid, lay: rod.Layout, theta0: jax.Array,
                entry: jax.Array, entry_dir: jax.Array, tip_force: jax.Array,
                iterate: bool = True):
    """Equilibrium joint rotations, implicitly differentiable.

    Args:
      lay: layout of the commanded actuation.
      theta0: (N, 2) rad: warm start.
      entry: (3,) m, entry_dir: (3,) unit, world frame.
      tip_force: (3,) N, world frame.
      iterate: static; False takes ``theta0`` as the root (it was found by
        ``stall_search``) and only attaches the implicit derivative.
    Returns:
      theta (N, 2) rad, iterations () int32, and the problem closure.
    """
    prob = _Problem(model, grid, lay, entry, rod.base_frame(entry_dir), tip_force)
    shape = theta0.shape

    def tangent_solve(lin, y):
        # lin is linear: materialise it once (the exact Jacobian of r).
        eye = jnp.eye(y.size, dtype=y.dtype).reshape(-1, *shape)
        mat = jax.vmap(lin)(eye).reshape(y.size, y.size).T
        return jnp.linalg.solve(mat, y.reshape(-1)).reshape(shape)

    def newton(_, x0):
        if not iterate:
            return x0, jnp.zeros((), x0.dtype)
        theta, it = prob.newton(x0)
        return theta, it.astype(x0.dtype)  # float aux: custom_root gives it a zero tangent

    theta, it = jax.lax.custom_root(prob.residual, theta0, newton, tangent_solve, has_aux=True)
    return theta, it.astype(jnp.int32), prob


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
    theta, _, prob = equilibrium(model, grid, lay, theta0, entry, entry_dir, tip_force,
                                 iterate=False)
    kin, phi, _, _, _, r = prob._eval(theta)
    finite = (jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(kin.nodes))
              & jnp.all(jnp.isfinite(r)))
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
