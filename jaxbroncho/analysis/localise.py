"""Localisation by differentiable rendering: the camera pose from one frame.

Owns the recovery of the endoscope camera's pose (the robot tip's position
and orientation) from an observed frame by minimising the image difference
through ``render``, and the pose error against a known truth. Reads
``render`` only (the pose is six numbers here, not a robot).

Model. The pose is parametrised about a start (p_0, R_0) by
q = (u, w), (6,): position p = p_0 + l u with l = ``position_unit`` (1 mm)
and rotation R = R_0 exp([a w]_x) with a = ``angle_unit_deg`` (1 degree) in
radians and w a rotation vector in the camera frame (Rodrigues' formula,
with its series near w = 0 so that the derivative there is exact). The
residual is the difference of the two frames after a separable Gaussian
blur of width sigma (pixels) per colour channel,

    r(q) = (G_sigma * I(p(q), R(q)) - G_sigma * I_obs) / sqrt(n),

n the number of values (H W 3), so |r|^2 is the mean squared difference.
sigma falls linearly from ``blur_px`` to ``blur_min_px`` over the first
``blur_share`` of the steps and stays there (coarse to fine: a blurred
frame has a wide basin, a sharp one a precise minimum). Every pixel's depth
and shading are differentiable in the pose (the tracer's last Newton step
onto the wall is the implicit derivative; the mucosa texture is a solid
function of the hit point), so dr/dq is exact away from silhouettes.

Two minimisers, each one ``lax.scan`` of ``steps`` iterations:
- ``"gauss_newton"`` (default): Levenberg-Marquardt. J = dr/dq ((n, 6), one
  forward-mode pass with 6 tangents), step (J^T J + lambda diag(J^T J)) d =
  -J^T r by a 6 x 6 Cholesky (no LAPACK call), accepted if it lowers |r|^2
  (lambda *= 0.3) and refused otherwise (lambda *= 4). Two renders and one
  Jacobian an iteration.
- ``"adam"``: plain gradient descent with Adam on |r|^2 (reverse mode,
  cosine-decayed step from ``learning_rate``): one render and one gradient
  an iteration, and many more iterations (docs/analysis.md compares them).

Limits: the basin is what the blur makes it. From offsets of 3 mm and 10
degrees in a main bronchus both minimisers converge (the tests and
notebooks/04_localisation.ipynb); from much larger ones, or where the view
is a featureless tube (roll about the axis is then seen only through the
mucosa texture), they may stop in another minimum. The observed frame must
be rendered with the same camera and shading as the model (a real
bronchoscope's frames would need its calibration and photometry).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxbroncho.analysis.sensitivity import check_shape, is_concrete
from jaxbroncho.checks import check_number
from jaxbroncho.render import CameraConfig, ShadingConfig, render

METHODS = ("gauss_newton", "adam")
# Adam's step decays on a cosine to this fraction of ``learning_rate``.
_FINAL_LR_FRACTION = 0.1
# The Gaussian kernel is cut at this many sigmas (or the image's edge).
_BLUR_RADIUS = 3.0


@dataclasses.dataclass(frozen=True)
class LocaliseConfig:
    """Settings of ``localise`` (static under jit).

    Attributes:
      steps: iterations (40).
      method: ``"gauss_newton"`` (Levenberg-Marquardt, default) or ``"adam"``.
      blur_px: the first iteration's Gaussian sigma, pixels (3).
      blur_min_px: the last iterations' sigma, pixels (0.3).
      blur_share: share of the steps over which sigma falls (0.6).
      damping: Levenberg-Marquardt's first lambda (0.01), relative to the
        diagonal of J^T J.
      learning_rate: Adam's first step, in parameter units (mm, degrees)
        per iteration (0.2); it decays on a cosine to a tenth.
      position_unit: metres per position parameter (1e-3).
      angle_unit_deg: degrees per rotation parameter (1).
    """

    steps: int = 40
    method: str = "gauss_newton"
    blur_px: float = 3.0
    blur_min_px: float = 0.3
    blur_share: float = 0.6
    damping: float = 1e-2
    learning_rate: float = 0.2
    position_unit: float = 1e-3
    angle_unit_deg: float = 1.0

    def __post_init__(self):
        c = "LocaliseConfig"
        check_number(c, "steps", self.steps, 1, 100_000, integer=True)
        if self.method not in METHODS:
            raise ValueError(f"{c}.method {self.method!r} unknown; use one of {METHODS}")
        check_number(c, "blur_px", self.blur_px, 0.0, 100.0, lo_open=True)
        check_number(c, "blur_min_px", self.blur_min_px, 0.0, self.blur_px, lo_open=True)
        check_number(c, "blur_share", self.blur_share, 0.0, 1.0)
        check_number(c, "damping", self.damping, 0.0, 1e6)
        check_number(c, "learning_rate", self.learning_rate, 0.0, 100.0, lo_open=True)
        check_number(c, "position_unit", self.position_unit, 0.0, 1.0, lo_open=True)
        check_number(c, "angle_unit_deg", self.angle_unit_deg, 0.0, 90.0, lo_open=True)

    def sigmas(self) -> np.ndarray:
        """(steps,) float: the blur sigma (pixels) of each iteration."""
        ramp = max(1, round(self.blur_share * self.steps))
        frac = np.minimum(np.arange(self.steps) / ramp, 1.0)
        return (self.blur_px + (self.blur_min_px - self.blur_px) * frac).astype(np.float32)


@struct.dataclass
class LocaliseResult:
    """Outcome of ``localise`` (S = ``LocaliseConfig.steps``).

    Attributes:
      position: (3,) float, m, world: the estimated camera position.
      rotation: (3, 3) float, camera-to-world: the estimated orientation.
      params: (S + 1, 6) float: q at the start of each iteration and at the
        end (mm, degrees with the default units; row 0 is zero, the start).
      loss: (S,) float: |r|^2 (the mean squared blurred-image difference) at
        each iteration's start, at that iteration's sigma.
      sigma: (S,) float, pixels: each iteration's blur.
    """

    position: jax.Array
    rotation: jax.Array
    params: jax.Array
    loss: jax.Array
    sigma: jax.Array


def rotation_from_vector(w: jax.Array) -> jax.Array:
    """(3, 3) exp([w]_x) of a rotation vector w (3,), radians (Rodrigues).

    Near w = 0 the coefficients sin t / t and (1 - cos t) / t^2 come from
    their series, so the value and the derivative stay exact there.
    """
    t2 = jnp.sum(w * w)
    small = t2 < 1e-6
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    zero = jnp.zeros((), w.dtype)
    k = jnp.stack([jnp.stack([zero, -w[2], w[1]]),
                   jnp.stack([w[2], zero, -w[0]]),
                   jnp.stack([-w[1], w[0], zero])])
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def pose_error(position: jax.Array, rotation: jax.Array, true_position: jax.Array,
               true_rotation: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(() m, () degrees): distance between the positions and the angle of R_true^T R.

    The angle is atan2(|axial part|, (trace - 1) / 2), accurate near zero
    (where arccos of the trace loses it to rounding).
    """
    d = true_rotation.T @ rotation
    axial = jnp.stack([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    angle = jnp.arctan2(0.5 * jnp.sqrt(jnp.sum(axial**2)), 0.5 * (jnp.trace(d) - 1.0))
    return jnp.sqrt(jnp.sum((position - true_position) ** 2)), jnp.degrees(angle)


def offset_pose(position: jax.Array, rotation: jax.Array, distance: float, angle_deg: float,
                key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A pose ``distance`` m and ``angle_deg`` degrees from (position (3,), rotation
    (3, 3)): moved along a random unit direction and turned about a random unit
    axis (camera frame) drawn from ``key``; ``pose_error`` of the two is
    (distance, angle_deg)."""
    k1, k2 = jax.random.split(key)
    u = jax.random.normal(k1, (3,), position.dtype)
    v = jax.random.normal(k2, (3,), position.dtype)
    u, v = u / jnp.sqrt(jnp.sum(u**2)), v / jnp.sqrt(jnp.sum(v**2))
    return (position + distance * u,
            rotation @ rotation_from_vector(jnp.deg2rad(angle_deg) * v))


def blur_matrix(n: int, sigma: jax.Array) -> jax.Array:
    """(n, n) float: rows of a Gaussian of width ``sigma`` (pixels), cut at 3
    sigma and renormalised at the image's edges; ``B @ x`` blurs a column."""
    i = jnp.arange(n, dtype=jnp.float32)
    d = i[:, None] - i[None, :]
    g = jnp.exp(-0.5 * (d / sigma) ** 2) * (jnp.abs(d) <= _BLUR_RADIUS * sigma + 0.5)
    return g / jnp.sum(g, axis=1, keepdims=True)


def blur(image: jax.Array, sigma: jax.Array) -> jax.Array:
    """(H, W, C) image blurred by a separable Gaussian of ``sigma`` pixels."""
    bh, bw = blur_matrix(image.shape[0], sigma), blur_matrix(image.shape[1], sigma)
    return jnp.einsum("ih,hwc,jw->ijc", bh, image, bw)


def pose_of(params: jax.Array, position0: jax.Array, rotation0: jax.Array,
            settings: LocaliseConfig) -> tuple[jax.Array, jax.Array]:
    """((3,) m, (3, 3)) the pose of parameters q (6,) about (position0, rotation0)."""
    w = params[3:] * jnp.deg2rad(settings.angle_unit_deg)
    return (position0 + settings.position_unit * params[:3],
            rotation0 @ rotation_from_vector(w))


def _spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x (m,) with a x = b for a small symmetric positive definite a (m, m):
    an unrolled Cholesky factorisation and two substitutions (no LAPACK)."""
    m = a.shape[0]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        s = a[j, j] - sum(low[j][k] ** 2 for k in range(j))
        low[j][j] = jnp.sqrt(jnp.maximum(s, 1e-30))
        for i in range(j + 1, m):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = []
    for i in range(m):
        y.append((b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return jnp.stack(x)


def localise(camera: CameraConfig, field, observed: jax.Array, position0: jax.Array,
             rotation0: jax.Array, settings: LocaliseConfig = LocaliseConfig(),
             shading: ShadingConfig = ShadingConfig()) -> LocaliseResult:
    """Estimate the camera pose that rendered ``observed``, from a start pose.

    Pure and jittable (``camera``, ``settings`` and ``shading`` static);
    shapes are checked always, values (a finite frame in [0, 1], a rotation)
    when concrete, before tracing. The method is in the module docstring.

    Args:
      camera: the camera that took the frame.
      field: the airway's render field (``render_grid_from_sdf``), as ``render``.
      observed: (H, W, 3) float in [0, 1]: the frame (no centreline overlay).
      position0: (3,) float, m, world: the start position.
      rotation0: (3, 3) float, camera-to-world: the start orientation.
      settings: ``LocaliseConfig``.
      shading: the frame's shading (static).
    Returns:
      ``LocaliseResult``: the estimated pose and the per-iteration history.
    """
    check_shape("observed", observed, camera.shape + (3,))
    check_shape("position0", position0, (3,))
    check_shape("rotation0", rotation0, (3, 3))
    if is_concrete(observed):
        obs = np.asarray(observed, np.float64)
        if not np.all(np.isfinite(obs)) or obs.min() < 0.0 or obs.max() > 1.0:
            raise ValueError("observed must be a finite frame with values in [0, 1]")
    for name, x in (("position0", position0), ("rotation0", rotation0)):
        if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"{name} must be finite")
    if is_concrete(rotation0):
        r = np.asarray(rotation0, np.float64)
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0.0:
            raise ValueError("rotation0 must be a rotation matrix (orthonormal, det +1)")
    observed = jnp.asarray(observed, jnp.float32)
    position0 = jnp.asarray(position0, jnp.float32)
    rotation0 = jnp.asarray(rotation0, jnp.float32)
    scale = 1.0 / np.sqrt(observed.size)

    def residual(q, sigma):  # (H W 3,), the module docstring's r
        p, rot = pose_of(q, position0, rotation0, settings)
        frame = render(camera, field, p, rot, shading)[0]
        return (blur(frame, sigma) - blur(observed, sigma)).ravel() * scale

    def gauss_newton(carry, sigma):
        q, lam = carry
        r, jvp = jax.linearize(lambda x: residual(x, sigma), q)
        jac = jax.vmap(jvp, out_axes=1)(jnp.eye(6, dtype=q.dtype))  # (n, 6)
        a, g = jac.T @ jac, jac.T @ r
        d = _spd_solve(a + lam * jnp.diag(jnp.diag(a)) + 1e-12 * jnp.eye(6), -g)
        loss = jnp.sum(r**2)
        better = jnp.sum(residual(q + d, sigma) ** 2) < loss
        q_next = jnp.where(better, q + d, q)
        return (q_next, jnp.where(better, 0.3 * lam, 4.0 * lam)), (q, loss)

    schedule = optax.cosine_decay_schedule(settings.learning_rate, settings.steps,
                                           _FINAL_LR_FRACTION)
    opt = optax.adam(schedule)

    def adam(carry, sigma):
        q, state = carry
        loss, grad = jax.value_and_grad(lambda x: jnp.sum(residual(x, sigma) ** 2))(q)
        updates, state = opt.update(grad, state, q)
        return (optax.apply_updates(q, updates), state), (q, loss)

    q0 = jnp.zeros(6, jnp.float32)
    sigmas = jnp.asarray(settings.sigmas())
    if settings.method == "gauss_newton":
        (q, _), (qs, losses) = jax.lax.scan(
            gauss_newton, (q0, jnp.asarray(settings.damping, jnp.float32)), sigmas)
    else:
        (q, _), (qs, losses) = jax.lax.scan(adam, (q0, opt.init(q0)), sigmas)
    position, rotation = pose_of(q, position0, rotation0, settings)
    return LocaliseResult(position=position, rotation=rotation,
                          params=jnp.concatenate([qs, q[None]]), loss=losses, sigma=sigmas)
