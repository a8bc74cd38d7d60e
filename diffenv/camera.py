"""Pinhole camera with gluLookAt semantics and stratified supersampling."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .errors import InputError

__all__ = ["Camera"]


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
    """

    eye: Float[Array, "3"]
    basis: Float[Array, "3 3"]
    fov_y: float = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    spp: int = eqx.field(static=True, default=1)
    seed: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if not (0.0 < self.fov_y < 180.0):
            raise InputError(f"must be in (0, 180) degrees, got {self.fov_y}", field="camera.fov_y")
        for name in ("width", "height", "spp"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"must be a positive integer, got {v!r}", field=f"camera.{name}")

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

        Raises:
            InputError: ``eye == target``, a zero-length ``up``, or ``up`` parallel to the view direction.
        """
        eye_np = np.asarray(eye, dtype=np.float64)
        f = np.asarray(target, dtype=np.float64) - eye_np
        up_np = np.asarray(up, dtype=np.float64)
        for name, v in (("eye", eye_np), ("target", f), ("up", up_np)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InputError(f"expected 3 finite numbers, got {v.tolist()}", field=f"camera.{name}")
        if np.linalg.norm(f) == 0:
            raise InputError("eye and target coincide", field="camera.target")
        if np.linalg.norm(up_np) == 0:
            raise InputError("up vector has zero length", field="camera.up")
        f = f / np.linalg.norm(f)
        r = np.cross(f, up_np)
        if np.linalg.norm(r) <= 1e-12 * np.linalg.norm(up_np):
            raise InputError("up vector is parallel to the view direction", field="camera.up")
        r = r / np.linalg.norm(r)
        u = np.cross(r, f)
        dtype = dtype or jnp.result_type(float)
        basis = jnp.asarray(np.stack([r, u, -f]), dtype=dtype)
        return cls(jnp.asarray(eye_np, dtype=dtype), basis, float(fov_y), int(width), int(height), int(spp), int(seed))

    def with_size(self, width: int, height: int) -> "Camera":
        """The same camera with another image size (same vertical field of view)."""
        return Camera(self.eye, self.basis, self.fov_y, int(width), int(height), self.spp, self.seed)

    def with_spp(self, spp: int, seed: int | None = None) -> "Camera":
        """The same camera with another sample count."""
        return Camera(self.eye, self.basis, self.fov_y, self.width, self.height, int(spp), self.seed if seed is None else int(seed))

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
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)  # never zero: the -b term has length 1
        return jnp.broadcast_to(self.eye, d.shape), d
