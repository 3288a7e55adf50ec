"""Quasi-static equilibrium of the rod with wall contact.

Equilibrium is the root of the joint-torque residual (N, 2), N m:

  r(theta) = k (theta - rest)                         bending (``rod.layout``)
           + A^T sum_{m past j} (p_m - x_j) x W_m     load moments about joint j

with W_m = k_c max(phi_m, 0) n_m the wall's penalty force on sample m
(reversed) and W_tip -= F for an optional dead tip load F. Without walls this
is the gradient of the rod's potential energy. It is solved by damped Newton
with an analytic Jacobian: the bending diagonal, the contact Gauss-Newton
term G^T K G (G = dphi/dtheta, dense 2N x 2N, built from two (M,3)x(3,2N)
products) and the geometric stiffness of the loads, sum_m W_m . d2 p_m, in
closed form A_a^T (S_b - tr S_b I) A_b for joints a <= b (S_b: first moment
of the loads past joint b). The change of the wall normal along the rod
enters as sum_m k phi_m J_m^T dn_m J_m (J_m = dp_m/dtheta); only the
difference between the stencil normal and the true depth gradient is left
out. A Marquardt damping (mu diag, adapted per iteration) restores positive
definiteness where the Jacobian is indefinite (buckling). Steps are capped per
joint, picked by a three-point line search on |r|^2 and taken only if they
lower it; iterations stop when max |r| < tol + rtol * L sum|W| or at ``max_iters``.

The solution is differentiated implicitly (``jax.lax.custom_root``): the
tangent solves J dtheta = -dr/dparams with the exact Jacobian of r, so
gradients flow from actuation, material and the wall to the shape without
unrolling the iterations. A non-finite result is rejected: the state keeps
its last finite shape and actuation and sets ``nonfinite``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import rod
from jaxbroncho.physics.config import RobotModel
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import contact_forces, gaps

_ALPHAS = (1.0, 0.5, 0.2)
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


def _jacobian(lay, kin, phi, normal, dn, w, kc):
    """Contact (2N, 2N) and geometric-stiffness (2N, 2N) parts of dr/dtheta.

    The contact part is bending + G^T K G + sum_m k phi_m J_m^T dn_m J_m
    (J_m = dp_m/dtheta, dn_m the wall-normal derivative).
    """
    n = lay.h.shape[0]
    m = 2 * n
    x = kin.nodes[:-1]
    a2 = jnp.transpose(kin.axes, (1, 0, 2)).reshape(3, 2 * n)  # column (j, p)
    b2 = jnp.transpose(jnp.cross(jnp.transpose(kin.axes, (0, 2, 1)), x[:, None, :]),
                       (2, 0, 1)).reshape(3, 2 * n)
    g = jnp.cross(kin.samples, normal) @ a2 - normal @ b2  # (M, 2N): dphi_m / dtheta
    down = (jnp.arange(m) // 2)[:, None] >= jnp.repeat(jnp.arange(n), 2)[None, :]
    g = jnp.where(down, g, 0.0)
    act = (phi > 0.0).astype(g.dtype) * kc
    h_gn = jnp.diag(jnp.repeat(lay.stiffness, 2)) + (g * act[:, None]).T @ g
    # dp_m/dtheta_(j,p) = a_jp x (p_m - x_j), zero upstream of joint j.
    at = a2.T  # (2N, 3)
    jm = jnp.cross(at[None], kin.samples[:, None, :]) - jnp.cross(at, jnp.repeat(x, 2, 0))[None]
    jm = jnp.where(down[..., None], jm, 0.0)  # (M, 2N, 3)
    curv = (kc * jnp.maximum(phi, 0.0))[:, None, None] * dn
    njm = jnp.einsum("mik,mak->mai", curv, jm)
    h_gn = h_gn + jnp.einsum("mai,mbi->ab", jm, njm)

    pw = jnp.einsum("mi,mj->mij", kin.samples, w).reshape(n, 2, 3, 3).sum(1)
    fw = w.reshape(n, 2, 3).sum(1)
    s = _suffix(pw) - jnp.einsum("ji,jk->jik", x, _suffix(fw))  # (N, 3, 3)
    q = s - jnp.trace(s, axis1=1, axis2=2)[:, None, None] * jnp.eye(3, dtype=s.dtype)
    qa = jnp.transpose(jnp.einsum("bij,bjq->biq", q, kin.axes), (1, 0, 2)).reshape(3, 2 * n)
    u = a2.T @ qa  # u[(a,p), (b,q)] = A_a^T S_b A_b
    ja = jnp.repeat(jnp.arange(n), 2)
    geo = jnp.where(ja[:, None] < ja[None, :], u,
                    jnp.where(ja[:, None] > ja[None, :], u.T, 0.5 * (u + u.T)))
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
        phi, normal, dn = gaps(self.grid, k.samples, self.lay.radius)
        w = _loads(phi, normal, self.model.contact_stiffness, self.tip_force)
        return k, phi, normal, dn, w, _residual(theta, self.lay, k, w)

    def residual(self, theta):
        return self._eval(theta)[-1]

    def tolerance(self, w):
        """() N m: tol + rtol * L * sum_m |W_m| (the residual's rounding floor)."""
        scale = self.lay.arc[-1] * jnp.sum(jnp.sqrt(jnp.sum(w * w, axis=-1)))
        return self.model.tol + self.model.rtol * scale

    def newton_step(self, theta, mu):
        """One Levenberg-Marquardt-damped Newton step.

        Returns (new theta, converged at theta, next damping). A step is taken
        only if it lowers |r|^2; otherwise the damping grows tenfold.
        """
        model = self.model
        k, phi, normal, dn, w, r = self._eval(theta)
        res = jnp.max(jnp.abs(r))
        done = res <= self.tolerance(w)
        h_gn, geo = _jacobian(self.lay, k, phi, normal, dn, w, model.contact_stiffness)
        diag = jnp.diag(h_gn)
        mat = h_gn + geo + jnp.diag(mu * diag)
        rv = r.reshape(-1)
        chol = jnp.linalg.cholesky(mat)
        y = jax.scipy.linalg.solve_triangular(chol, -rv, lower=True)
        d = jax.scipy.linalg.solve_triangular(chol.T, y, lower=False).reshape(theta.shape)
        ok = jnp.all(jnp.isfinite(d))
        d = jnp.where(ok, d, 0.0)
        big = jnp.max(jnp.abs(d))
        d = d * jnp.minimum(1.0, model.max_rotation / jnp.maximum(big, 1e-30))
        merits = jnp.stack([jnp.sum(self.residual(theta + a * d) ** 2) for a in _ALPHAS])
        pick = jnp.argmin(merits)
        alpha = jnp.asarray(_ALPHAS, theta.dtype)[pick]
        accept = ok & (merits[pick] < jnp.sum(rv * rv)) & ~done
        mu_next = jnp.where(accept, jnp.where(pick == 0, mu * 0.3, mu), mu * 10.0)
        mu_next = jnp.clip(mu_next, _MU_MIN, _MU_MAX)
        return jnp.where(accept, theta + alpha * d, theta), done, mu_next

    def newton(self, theta0):
        """Iterate to the tolerance: (theta, () int32 iterations that moved the rod)."""

        def cond(c):
            _, it, done, _ = c
            return (it < self.model.max_iters) & ~done

        def body(c):
            theta, it, _, mu = c
            new, done, mu = self.newton_step(theta, mu)
            return new, it + (~done).astype(jnp.int32), done, mu

        dt = theta0.dtype
        init = (theta0, jnp.int32(0), jnp.array(False), jnp.asarray(_MU_START, dt))
        theta, it, _, _ = jax.lax.while_loop(cond, body, init)
        return theta, it


def equilibrium(model: RobotModel, grid: SDFGrid, lay: rod.Layout, theta0: jax.Array,
                entry: jax.Array, entry_dir: jax.Array, tip_force: jax.Array):
    """Equilibrium joint rotations, implicitly differentiable.

    Args:
      lay: layout of the commanded actuation.
      theta0: (N, 2) rad: warm start.
      entry: (3,) m, entry_dir: (3,) unit, world frame.
      tip_force: (3,) N, world frame.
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
        theta, it = prob.newton(x0)
        return theta, it.astype(x0.dtype)  # float aux: custom_root gives it a zero tangent

    theta, it = jax.lax.custom_root(prob.residual, theta0, newton, tangent_solve, has_aux=True)
    return theta, it.astype(jnp.int32), prob


def solve(model: RobotModel, grid: SDFGrid, state: RobotState, entry: jax.Array,
          entry_dir: jax.Array, tip_force: jax.Array | None = None) -> RobotState:
    """Stage: quasi-static equilibrium for ``state.actuation``, warm started.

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
    lay = rod.layout(model, state.actuation)
    theta0 = rod.remap(state.theta, state.rest, state.arc, lay)
    theta, it, prob = equilibrium(model, grid, lay, theta0, entry, entry_dir, tip_force)
    kin, phi, _, _, w, r = prob._eval(theta)
    residual = jnp.max(jnp.abs(r))
    tolerance = prob.tolerance(w)
    finite = (jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(kin.nodes))
              & jnp.isfinite(residual))
    new = state.replace(
        solved_actuation=state.actuation,
        theta=theta,
        rest=lay.rest,
        arc=lay.arc,
        nodes=kin.nodes,
        tip_frame=kin.frames[-1],
        contact_force=contact_forces(phi, model.contact_stiffness),
        penetration=jnp.maximum(jnp.max(phi), 0.0),
        residual=residual,
        iterations=it,
        converged=finite & (residual <= tolerance),
        nonfinite=~finite,
    )
    old = state.replace(actuation=state.solved_actuation, nonfinite=jnp.array(True),
                        converged=jnp.array(False))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
