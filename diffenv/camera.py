"""Pinhole camera with gluLookAt semantics and stratified supersampling."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .errors import InputError
from .limits import (
    FOV_MAX,
    FOV_MIN,
    IMAGE_SIZE_MAX,
    RENDER_BYTES_PER_RAY,
    SEED_MAX,
    SPP_MAX,
    check_allocation,
    check_coords,
    check_count,
    show_value,
)
from .safemath import sum_last

__all__ = ["Camera"]


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _safe_scale(v: np.ndarray) -> np.ndarray:
    """``v`` divided by its largest component when its squared norm would not be a normal float64."""
    m = np.max(np.abs(v))
    return v / m if not 1e-150 < m < 1e150 else v


def _int(v, field: str) -> int:
    """``v`` as an ``int`` if it is an integer (a float such as 8.5, or 8.0, is not), else :class:`InputError`."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise InputError(f"expected an integer, got {show_value(v)}", field=field)
    return int(v)


def _point(v, field: str, *, bounded: bool = True) -> np.ndarray:
    """``v`` as 3 finite float64 numbers (within ``|x_i| <= 1e6`` if ``bounded``), else :class:`InputError`."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"expected 3 finite numbers, got {v!r}", field=field) from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        shown = list(v) if isinstance(v, (list, tuple)) else a.tolist() if a.size < 7 else f"shape {a.shape}"
        raise InputError(f"expected 3 finite numbers, got {shown}", field=field)
    if bounded:
        check_coords(a, field)
    return a


class Camera(eqx.Module):
    """A pinhole camera. The camera looks along its own -z axis; +x is right and +y is up.

    Image row 0 is the top row and column 0 the left column; pixel ``(row, col)`` has its centre
    at ``(col + 0.5, row + 0.5)``. With ``spp == 1`` each pixel has one ray through its centre;
    with ``spp > 1`` samples are stratified inside the pixel (a jittered ``k x k`` grid when
    ``spp = k*k``, else n-rooks), deterministically from ``seed``.

    Attributes:
        eye: ``(3,)`` camera position.
        basis: ``(3, 3)`` rows are the camera's right, up and backward (+z) unit axes in world space.
        fov_y: vertical field of view in degrees (static).
        width, height: image size in pixels (static).
        spp: samples per pixel (static).
        seed: jitter seed (static).

    Construction checks the limits listed in :meth:`look_at` (:class:`~diffenv.InputError`
    naming the field), including an estimate of a render's memory before anything is allocated.
    """

    eye: Float[Array, "3"]
    basis: Float[Array, "3 3"]
    fov_y: float = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    spp: int = eqx.field(static=True, default=1)
    seed: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        fov = self.fov_y
        if not _is_real(fov) or not FOV_MIN <= fov <= FOV_MAX:
            want = f"a vertical field of view in [{FOV_MIN:g}, {FOV_MAX:g}] degrees"
            raise InputError(f"expected {want}, got {show_value(fov)}", field="camera.fov_y")
        check_count(self.width, "camera.width", IMAGE_SIZE_MAX)
        check_count(self.height, "camera.height", IMAGE_SIZE_MAX)
        check_count(self.spp, "camera.spp", SPP_MAX)
        check_count(self.seed, "camera.seed", SEED_MAX, minimum=0)
        try:
            eye = np.asarray(self.eye)
        except Exception:  # a tracer inside jit: its values are unknown
            eye = None
        if eye is not None:
            check_coords(eye, "camera.eye")
        # The estimate before anything is allocated: rays() and a render hold a few arrays per ray.
        rays = self.width * self.height * self.spp
        per_ray = RENDER_BYTES_PER_RAY * jnp.dtype(self.basis.dtype).itemsize / 4
        check_allocation(rays * per_ray, f"a {self.width}x{self.height} render at {self.spp} spp ({rays:,} rays)", field="camera")

    @classmethod
    def look_at(
        cls,
        eye: Float[ArrayLike, "3"],
        target: Float[ArrayLike, "3"],
        up: Float[ArrayLike, "3"] = (0.0, 1.0, 0.0),
        fov_y: float = 45.0,
        width: int = 64,
        height: int = 64,
        *,
        spp: int = 1,
        seed: int = 0,
        dtype=None,
    ) -> "Camera":
        """gluLookAt: look from ``eye`` at ``target`` with ``up`` as the approximate up direction.

        Limits (:mod:`diffenv.limits`): ``eye`` and ``target`` within ``|x_i| <= 1e6``; ``up``
        any non-zero finite length; ``fov_y`` in [0.001, 179.999] degrees; ``width`` and
        ``height`` integers in [1, 16384], ``spp`` in [1, 4096], ``seed`` in [0, 2**32 - 1]; and
        the render's estimated memory (:data:`~diffenv.limits.RENDER_BYTES_PER_RAY` per ray)
        within half the machine's physical memory.

        Raises:
            InputError: naming the field (``camera.eye``, ...): a value out of its range, ``eye ==
                target``, a zero-length ``up``, ``up`` parallel to the view direction, or a
                camera too large for the memory.
        """
        eye_np = _point(eye, "camera.eye")
        target_np = _point(target, "camera.target")
        up_np = _point(up, "camera.up", bounded=False)
        f = target_np - eye_np
        if not np.any(f):
            raise InputError("eye and target coincide", field="camera.target")
        if not np.any(up_np):
            raise InputError("up vector has zero length", field="camera.up")
        # Vectors whose squared length would overflow (up = 1e300) or underflow (a target 1e-320
        # from the eye) are divided by their largest component first. Others are left as they
        # are, so that ordinary cameras keep bit-identical bases (a rescaling moves the rays by an
        # ulp, which matters at the singular points the gradient tests sit on).
        f = _safe_scale(f)
        f = f / np.linalg.norm(f)
        up_np = _safe_scale(up_np)
        r = np.cross(f, up_np)
        if np.linalg.norm(r) <= 1e-12 * np.linalg.norm(up_np):
            raise InputError("up vector is parallel to the view direction", field="camera.up")
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        if not _is_real(fov_y):
            raise InputError(f"expected a number of degrees, got {show_value(fov_y)}", field="camera.fov_y")
        dtype = dtype or jnp.result_type(float)
        basis = jnp.asarray(np.stack([r, u, -f]), dtype=dtype)
        return cls(
            jnp.asarray(eye_np, dtype=dtype),
            basis,
            float(fov_y),
            _int(width, "camera.width"),
            _int(height, "camera.height"),
            _int(spp, "camera.spp"),
            _int(seed, "camera.seed"),
        )

    def with_size(self, width: int, height: int) -> "Camera":
        """The same camera with another image size (same vertical field of view)."""
        return Camera(self.eye, self.basis, self.fov_y, _int(width, "camera.width"), _int(height, "camera.height"), self.spp, self.seed)

    def with_spp(self, spp: int, seed: int | None = None) -> "Camera":
        """The same camera with another sample count."""
        seed = self.seed if seed is None else _int(seed, "camera.seed")
        return Camera(self.eye, self.basis, self.fov_y, self.width, self.height, _int(spp, "camera.spp"), seed)

    def sample_offsets(self) -> Float[Array, "spp H W 2"]:
        """Sample positions inside each pixel, in [0, 1)^2 (x right, y down); 0.5 is the centre."""
        n, H, W = self.spp, self.height, self.width
        dtype = self.basis.dtype
        if n == 1:
            return jnp.full((1, H, W, 2), 0.5, dtype)
        key = jax.random.PRNGKey(self.seed)
        kj, kp = jax.random.split(key)
        jitter = jax.random.uniform(kj, (n, H, W, 2), dtype)
        k = math.isqrt(n)
        if k * k == n:
            i = jnp.arange(n)
            cell = jnp.stack([i % k, i // k], axis=-1).astype(dtype)[:, None, None, :]
            return (cell + jitter) / k
        # n-rooks: x strata in order, y strata permuted per pixel.
        perm = jnp.argsort(jax.random.uniform(kp, (H, W, n)), axis=-1)
        xs = jnp.arange(n, dtype=dtype)[:, None, None]
        ys = jnp.moveaxis(perm, -1, 0).astype(dtype)
        return jnp.stack([(xs + jitter[..., 0]) / n, (ys + jitter[..., 1]) / n], axis=-1)

    def rays(self) -> tuple[Float[Array, "spp H W 3"], Float[Array, "spp H W 3"]]:
        """Ray origins and unit directions, ``(spp, H, W, 3)`` each."""
        H, W = self.height, self.width
        off = self.sample_offsets()
        col = jnp.arange(W, dtype=off.dtype)[None, None, :]
        row = jnp.arange(H, dtype=off.dtype)[None, :, None]
        th = math.tan(math.radians(self.fov_y) / 2)
        aspect = W / H
        x = (2.0 * (col + off[..., 0]) / W - 1.0) * th * aspect
        y = (1.0 - 2.0 * (row + off[..., 1]) / H) * th
        r, u, b = self.basis
        d = x[..., None] * r + y[..., None] * u - b
        d = d / jnp.sqrt(sum_last(d * d, keepdims=True))  # never zero: the -b term has length 1
        return jnp.broadcast_to(self.eye, d.shape), d
