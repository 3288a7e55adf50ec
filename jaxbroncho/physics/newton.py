"""The equilibrium problem of one robot and one damped Newton iteration on it.

Equilibrium is the root of the joint-torque residual (N, 2), N m:

  r(theta) = k (theta - rest)                         bending (``rod.layout``)
           + A^T sum_{m past j} (p_m - x_j) x W_m     load moments about joint j

with W_m = k_c max(phi_m, 0) n_m the wall's penalty force on sample m
(reversed) and W_tip -= F for an optional dead tip load F. ``Problem``
evaluates it (``Eval``: kinematics, wall gaps, loads, residual), its
potential energy and its float32 rounding floor (``Problem.tolerance``),
and takes one damped Newton step: the exact analytic Jacobian (``jacobian``:
the bending diagonal, the contact term sum_m J_m^T C_m J_m with C_m =
dW_m/dp, the stencil's exact depth gradient and normal derivative, so not
symmetric, from 3x3 suffix sums along the chain, and the geometric stiffness
of the loads in closed form A_a^T (S_b - tr S_b I) A_b for joints a <= b;
together they are rank 6 above and below the diagonal, so the matrix is
semiseparable, ``Chain``). A Marquardt damping (mu diag, adapted per
iteration) handles indefinite Jacobians (buckling); the system is solved
from the generators by block elimination along the chain, from the tip back
with 2x2 Schur pivots and no refinement (an inexact Newton direction,
``DIRECTION_REFINE``; ``Chain.solve``: O(N) per iteration, no dense matrix,
no LAPACK call, whose batched kernels deadlock XLA's thread pool when two
run at once).
Steps are capped per joint and taken by a two-point line search (the full
step, and the step to just past the first new contact,
``predicted_gap``, or 0.2): the longer that lowers the total potential
energy (Armijo), else the one that lowers |r|^2 most; iterations stop when
max |r| < tol + rtol * L sum|W| + k_c eps |p| L sqrt(n_touching).

It knows nothing of actuation changes, stalls or batching: ``solver`` runs
these iterations in its stall search and differentiates the root.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxbroncho.physics import rod
from jaxbroncho.physics.wall import gaps

_ALPHAS = (1.0, 0.2)  # line search: full step; the last is replaced by a contact onset
MU_MIN, MU_START, MU_MAX = 1e-4, 1e-2, 1e4  # Marquardt damping (relative to the diagonal)
# Refinement steps of the chain solve for a Newton (and warm-start) direction:
# none. Newton evaluates the residual exactly at every iterate, so the
# elimination's rounding error (relative residual ~1e-6-1e-3) only perturbs the
# path, not the root; on random rollouts the iteration counts and shapes equal
# the refined solve's to within the solver's own rounding noise
# (docs/log/physics.md, 2026-12-24), at a third less solve time. The implicit
# gradient (``solver.equilibrium``) still refines once: there the solve's
# error is the gradient's.
DIRECTION_REFINE = 0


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
class Chain:
    """dr/dtheta (2N, 2N) of the serial chain from per-joint generators.

    Block (j, k) (2 x 2; joints j, k) is gn[j] + geo[j] for j == k,
    up_l[j]^T up_r[k] for j < k and lo_l[j]^T lo_r[k] for j > k; the
    generators are (N, r, 2) (r = 6 from ``jacobian``: the contact term and
    the geometric stiffness share their rows), so the whole matrix is two
    (2N, r) x (r, 2N) products, and it is solved in O(N r^2) without forming
    it (``solve``). gn (N, 2, 2) is the diagonal of the bending and contact
    part (whose diagonal scales the Marquardt damping), geo (N, 2, 2) that of
    the geometric part; units N m/rad throughout.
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

    def diagonal(self, mu):
        """(N, 2, 2) the damped diagonal blocks D_j = gn[j] + geo[j] + mu |diag(gn[j])|."""
        dg = jnp.abs(jnp.diagonal(self.gn, axis1=-2, axis2=-1))
        return self.gn + self.geo + (mu * dg)[:, :, None] * jnp.eye(2, dtype=dg.dtype)

    def matvec(self, mu, x):
        """(N, 2) the damped matrix times x (N, 2), O(N r) from the generators.

        (M x)_j = D_j x_j + U_j^T g_j + L_j^T f_j with the running sums
        f_j = sum_{k<j} R_k x_k and g_j = sum_{k>j} V_k x_k (U = up_l,
        V = up_r, L = lo_l, R = lo_r).
        """
        rx = jnp.einsum("jri,ji->jr", self.lo_r, x)
        vx = jnp.einsum("jri,ji->jr", self.up_r, x)
        f = jnp.cumsum(rx, axis=0) - rx
        g = _suffix(vx) - vx
        return (jnp.einsum("jab,jb->ja", self.diagonal(mu), x)
                + jnp.einsum("jri,jr->ji", self.up_l, g)
                + jnp.einsum("jri,jr->ji", self.lo_l, f))

    def factor(self, mu, rhs):
        """Block elimination of the damped matrix from the tip back, O(N r^2).

        With U = up_l, V = up_r, L = lo_l, R = lo_r, f_k = sum_{j<k} R_j x_j
        and the tail's response sum_{j>k} V_j x_j = G_k f_{k+1} + h_k
        (G_{N-1} = 0, h_{N-1} = 0), joint k's equation
        D_k x_k + U_k^T (G_k f_{k+1} + h_k) + L_k^T f_k = b_k with
        f_{k+1} = f_k + R_k x_k gives x_k = a_k + B_k f_k, where
        S_k = D_k + U_k^T G_k R_k (the 2x2 Schur pivot),
        a_k = S_k^{-1} (b_k - U_k^T h_k), B_k = -S_k^{-1} (U_k^T G_k + L_k^T),
        and then G_{k-1} = G_k + W_k B_k, h_{k-1} = h_k + W_k a_k with
        W_k = G_k R_k + V_k. The pivots are not exchanged across joints (no
        pivoting); a singular pivot gives non-finite output.

        Args:
          mu: () the Marquardt damping (relative to |diag(gn)|).
          rhs: (N, 2) b, the first right-hand side, eliminated in the same sweep.
        Returns:
          (``ChainFactor``, its solution x (N, 2) for rhs).
        """
        r = self.up_l.shape[1]
        dt = self.gn.dtype

        def back(carry, t):
            g, h = carry  # (r, r) G_k, (r,) h_k
            dk, u, v, lo, rk, bk = t
            ut = u.T
            gr = _mm(g, rk)
            sinv = _inv2(dk + _mm(ut, gr))
            b_k = -_mm(sinv, _mm(ut, g) + lo.T)
            a_k = _mv(sinv, bk - _mv(ut, h))
            w = gr + v
            return (g + _mm(w, b_k), h + _mv(w, a_k)), (sinv, b_k, w, a_k)

        init = (jnp.zeros((r, r), dt), jnp.zeros(r, dt))
        xs = (self.diagonal(mu), self.up_l, self.up_r, self.lo_l, self.lo_r, rhs)
        _, (sinv, b_k, w, a_k) = jax.lax.scan(back, init, xs, reverse=True)
        fac = ChainFactor(sinv=sinv, b=b_k, w=w, u=self.up_l, r=self.lo_r)
        return fac, fac.forward(a_k)

    def solve(self, mu, b, refine: int = 1):
        """(N, 2) x with (damped matrix) x = b (N, 2): LAPACK-free, O(N r^2).

        ``factor``, then ``refine`` steps of iterative refinement,
        x += solve(b - M x) with the generator ``matvec`` (each O(N r)). On
        damped Jacobians from random rollouts in the default airway one step
        brings the elimination (no pivoting) to dense LU's accuracy in
        float32 (residual |Mx - b| / |b| median 8e-7, 99th percentile 1.4e-4,
        against LU's 7e-7 and 1.3e-4 at mu = 1e-4; docs/physics.md); a
        second step gains nothing, the matvec's own rounding being the floor.
        """
        fac, x = self.factor(mu, b)
        for _ in range(refine):
            x = x + fac.solve(b - self.matvec(mu, x))
        return x


def _mm(a, b):
    """(i, k) @ (k, j) as a multiply and sum: under vmap, XLA on CPU runs these
    tiny batched products about twice as fast fused as through its dot kernel."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def _mv(a, x):
    """(i, k) @ (k,) as a multiply and sum (see ``_mm``)."""
    return jnp.sum(a * x[None, :], axis=1)


def _inv2(s):
    """(2, 2) closed-form inverse; a singular s gives inf or nan entries."""
    det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    return jnp.stack([jnp.stack([s[1, 1], -s[0, 1]]),
                      jnp.stack([-s[1, 0], s[0, 0]])]) / det


@struct.dataclass
class ChainFactor:
    """``Chain.factor``'s elimination, per joint k (N leading): sinv (2, 2)
    S_k^{-1}, b (2, r) B_k, w (r, 2) W_k, u (r, 2) U_k, r (r, 2) R_k."""

    sinv: jax.Array
    b: jax.Array
    w: jax.Array
    u: jax.Array
    r: jax.Array

    def forward(self, a):
        """(N, 2) x_k = a_k + B_k f_k from the base, f_{k+1} = f_k + R_k x_k (f_0 = 0)."""

        def fwd(f, t):
            ak, bk, rk = t
            x = ak + _mv(bk, f)
            return f + _mv(rk, x), x

        _, x = jax.lax.scan(fwd, jnp.zeros(self.u.shape[1], a.dtype), (a, self.b, self.r))
        return x

    def solve(self, rhs):
        """(N, 2) the solution for another rhs (N, 2), O(N r).

        a_k = S_k^{-1} (b_k - U_k^T h_k), h_{k-1} = h_k + W_k a_k from the tip
        (h_{N-1} = 0), then ``forward``.
        """

        def back(h, t):
            sinv, w, u, bk = t
            a = _mv(sinv, bk - _mv(u.T, h))
            return h + _mv(w, a), a

        _, a = jax.lax.scan(back, jnp.zeros(self.u.shape[1], rhs.dtype),
                            (self.sinv, self.w, self.u, rhs), reverse=True)
        return self.forward(a)


def jacobian(lay, kin, touching, phi, normal, dwall, w, kc) -> Chain:
    """dr/dtheta as a ``Chain``: contact (with bending) and geometric stiffness.

    The contact part is bending + sum_m J_m^T C_m J_m with J_m = dp_m/dtheta
    and C_m = d(k phi^+ n)/dp = k [phi_m > 0] n_m dphi_m^T + k phi_m^+ dn_m
    (exact for the stencil, so not symmetric). Joint j moves sample m (on
    element e_m >= j) by J_mj = ([x_j]x - [p_m]x) A_j, so block (j, k) only
    needs 3x3 suffix sums, over the elements past b = max(j, k), of C,
    C [p]x, C^T [p]x and [p]x^T C [p]x: rank-6 generators per joint, no
    (M, 2N, 3) tensor. The geometric part is the closed form
    A_a^T (S_b - tr S_b I) A_b for a < b (rank 3), its transpose below; its
    generators' rows A are the contact part's, so the sum stays rank 6.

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
    # The geometric part's generators (axes, qa) share the rows of axes with
    # the contact part's, so both fold into rank 6: the rows of axes pair
    # with upper_r[3:] + qa above the diagonal, with lower_l[3:] + qa below.
    pad = jnp.concatenate([jnp.zeros_like(qa), qa], axis=1)
    return Chain(gn=gn, geo=geo, up_l=upper_l, up_r=upper_r + pad,
                 lo_l=lower_l + pad, lo_r=lower_r)


@struct.dataclass
class Eval:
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


def select(c, a, b):
    """Pytree ``where``: a where the () bool c holds, else b."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def evaluate(model, grid, entry, base, tip_force, theta, lay) -> Eval:
    """Kinematics, wall gaps, loads and residual of the shape theta (N, 2) rad on ``lay``."""
    k = rod.forward(theta, lay.h, entry, base)
    phi, normal, dn, dphi = gaps(grid, k.samples, lay.radius)
    w = _loads(phi, normal, model.contact_stiffness, tip_force)
    return Eval(k, phi, normal, dn, dphi, w, _residual(theta, lay, k, w))


def newton_direction(model, theta, lay, ev, mu):
    """(N, 2) rad: the Levenberg-Marquardt-damped Newton step at theta, capped per joint."""
    ch = jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                  ev.w, model.contact_stiffness)
    d = ch.solve(mu, -ev.r, refine=DIRECTION_REFINE)  # inexact Newton (see DIRECTION_REFINE)
    d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
    big = jnp.max(jnp.abs(d))
    return d * jnp.minimum(1.0, model.max_rotation / jnp.maximum(big, 1e-30))


# Trace caches for the stall search, the one exception to "library code does
# not call jit" (STYLE.md 5): a step evaluates the residual a dozen times and
# takes several Newton directions, and JAX traces a jitted function once per
# argument shapes (its batched copies once per batch axes) where it would
# trace the plain one at every call. XLA inlines the calls, so the search
# computes the same numbers bit for bit, and tracing an env step takes about
# a third of the time (docs/log/physics.md). Only the search uses them: it
# is never differentiated (its outputs carry no tangent), whereas the
# linearised and transposed copy of a jitted call is another program that
# rounds differently, so ``solver.equilibrium`` keeps the plain functions.
evaluate_traced_once = jax.jit(evaluate)
newton_direction_traced_once = jax.jit(newton_direction)


class Problem:
    """One solve's fixed data (a plain closure inside one trace, not a pytree).

    ``traced_once``: evaluate through the trace caches (``evaluate_traced_once``;
    the stall search only, never differentiated).
    """

    def __init__(self, model, grid, entry, base, tip_force, traced_once: bool = False):
        self.model, self.grid = model, grid
        self.entry, self.base, self.tip_force = entry, base, tip_force
        self.traced_once = traced_once

    def eval(self, theta, lay) -> Eval:
        f = evaluate_traced_once if self.traced_once else evaluate
        return f(self.model, self.grid, self.entry, self.base, self.tip_force, theta, lay)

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
        f = newton_direction_traced_once if self.traced_once else newton_direction
        return f(self.model, theta, lay, ev, mu)

    def line_search(self, theta, lay, ev, d, mu, restart, restart_lay, do_restart):
        """Take the step d by a two-point line search, or restart.

        Returns (theta', its ``Eval``, next damping). The longest step that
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
        rise = predicted_gap(ev.kin, ev.phi, ev.dphi, d) - ev.phi
        hits = (ev.phi <= 0.0) & (ev.phi + rise > 0.0)
        onset = jnp.min(jnp.where(hits, -ev.phi / jnp.where(hits, rise, 1.0), 1.0))
        a_last = jnp.where(jnp.any(hits), jnp.clip(1.1 * onset, 0.01, 1.0), _ALPHAS[-1])
        alphas = jnp.asarray(_ALPHAS[:-1], theta.dtype)
        alphas = jnp.concatenate([alphas, a_last[None].astype(theta.dtype)])
        trials = [theta + alphas[i] * d for i in range(len(_ALPHAS))]
        first = jnp.where(do_restart, restart, trials[0])
        evals = ([self.eval(first, select(do_restart, restart_lay, lay))]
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
            new_ev = select(pick == i, evals[i], new_ev)
        mu_next = jnp.where(accept, jnp.where(pick == 0, mu * 0.1, mu), mu * 10.0)
        theta_next = jnp.where(do_restart, restart, jnp.where(accept, new_theta, theta))
        ev_next = select(do_restart, restart_ev, select(accept, new_ev, ev))
        mu_next = jnp.where(do_restart, MU_START, jnp.clip(mu_next, MU_MIN, MU_MAX))
        return theta_next, ev_next, mu_next.astype(mu.dtype)


def predicted_gap(kin, phi, dphi, d):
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
