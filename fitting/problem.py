"""Problem: targets, masks and cached geometry passes over one or many views, and their residuals."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

import diffenv
from diffenv import InputError, exported

from .masks import object_mask, view_pass
from .nuisance import render_planes

__all__ = ["Image", "Mask", "Problem", "with_model"]

# A target image; a mask of per-pixel weights (one weight, or one per channel, which are averaged).
Image = Float[ArrayLike, "H W 3"]
Mask = Float[ArrayLike, "H W"] | Float[ArrayLike, "H W 1"] | Float[ArrayLike, "H W 3"]


def with_model(scene: diffenv.Scene, model: str) -> diffenv.Scene:
    """The same scene shaded with another model.

    ``exit="fresnel"`` belongs to the Fresnel models (fresnel, dispersion): for any other model
    the exit becomes ``"transmit"`` (a dielectric weights every exit by its own ``1 - F``), so a
    scene set up for a Fresnel fit can be refitted with, e.g., ``model="dielectric"``.
    """
    exit_mode = scene.exit if model in ("fresnel", "dispersion") else "transmit"
    return dataclasses.replace(scene, model=model, exit=exit_mode)


class Problem(eqx.Module):
    """Targets, masks and cached geometry passes for a set of views.

    Attributes:
        scenes: one :class:`diffenv.Scene` per view (all with the same model).
        passes: the cached :func:`diffenv.geometry_pass` of each view (``None`` once a fit on
            normal equations has stacked its own copy of them).
        targets: per view ``(H, W, 3)``, in the default float type.
        weights: per view ``(H, W, 1)``, the mask (1 = fit, 0 = ignore; fractional allowed).
        textures: per view the prepared cube map (:func:`diffenv.prepare_texture`), shared by
            views with the same environment; ``None`` prepares them inside every render.
    """

    scenes: tuple
    passes: tuple
    targets: tuple
    weights: tuple
    textures: tuple | None = None

    @classmethod
    def build(
        cls,
        scenes: diffenv.Scene | Sequence[diffenv.Scene],
        targets: Image | Sequence[Image],
        masks: Mask | Sequence[Mask | None] | str | None = None,
        model: str | None = None,
    ) -> "Problem":
        """Validate shapes and compute each view's geometry pass once.

        One scene serves every target. ``masks``: one per target (``None``: every pixel weighs 1);
        a 3-channel mask is averaged over its channels; ``"object"``: each view's object pixels
        shrunk by a margin (:func:`fitting.masks.object_mask`), for photographs whose background
        is not the environment map. ``model`` re-shades every scene with it.

        Raises :class:`InputError` when the counts differ, a target or mask does not match its
        camera, a target holds NaN/Inf (or, in float32, a value beyond its range) where its
        weight is > 0 (where it is 0 any value is allowed, and taken as 0), a mask weight is
        negative or not finite, a mask selects no pixel (``masks[i]``: every weight 0), or the
        object covers no pixel of a view where its mask selects (``scenes[i]``: such a view has
        no pixel a material parameter changes). Every target and mask is checked before any
        view's geometry pass is computed, but for ``masks="object"``, whose masks are made from
        the passes (computed once, for the masks and the fit).
        """
        if isinstance(scenes, diffenv.Scene):
            scenes = [scenes]
        scenes = list(scenes)
        if not isinstance(targets, (list, tuple)):
            targets = [targets]
        targets = list(targets)
        if len(scenes) == 1 and len(targets) > 1:
            scenes = scenes * len(targets)
        if len(scenes) != len(targets):
            raise InputError(f"got {len(scenes)} scenes for {len(targets)} target images", field="targets")
        if model is not None:
            scenes = [with_model(s, model) for s in scenes]
        passes = None
        if isinstance(masks, str):
            if masks != "object":
                raise InputError(f"expected 'object', a mask or a list of masks, got {masks!r}", field="masks")
            # The views' own passes (kept for the fit below): one compiled program for both.
            passes = [view_pass(s) for s in scenes]
            masks = [object_mask(s, geometry_pass=gp) for s, gp in zip(scenes, passes, strict=True)]
        if masks is None:
            masks = [None] * len(targets)
        masks = list(masks) if isinstance(masks, (list, tuple)) else [masks]
        if len(masks) != len(targets):
            raise InputError(f"got {len(masks)} masks for {len(targets)} target images", field="masks")
        dtype = jnp.result_type(float)
        # Every target and mask is checked before any geometry pass is computed (and compiled), so
        # that a bad last view fails at once (object masks excepted: they are made from the passes).
        tg, wt, given = [], [], []
        for i, (s, t, m) in enumerate(zip(scenes, targets, masks, strict=True)):
            t = np.asarray(t, dtype=np.float64)
            H, W = s.camera.height, s.camera.width
            if t.ndim != 3 or t.shape[2] != 3:
                raise InputError(f"expected an RGB image (H, W, 3), got shape {t.shape}", field=f"targets[{i}]")
            if t.shape[:2] != (H, W):
                raise InputError(f"target is {t.shape[1]}x{t.shape[0]} but its camera is {W}x{H}", field=f"targets[{i}]")
            given.append(m is not None)
            if m is None:
                m = np.ones((H, W, 1))
            m = np.asarray(m, dtype=np.float64)
            if m.ndim == 2:
                m = m[..., None]
            if m.shape[:2] != (H, W) or m.shape[2] not in (1, 3):
                raise InputError(f"mask of shape {m.shape} does not match its camera ({H}x{W})", field=f"masks[{i}]")
            # Fix (fitting tests): a mask with NaN or negative weights made residuals NaN (sqrt of
            # the weight) and the fit died late with numpy's "SVD did not converge"; reject it here.
            if not np.all(np.isfinite(m)) or np.any(m < 0):
                raise InputError("mask weights must be finite and >= 0", field=f"masks[{i}]")
            m = m.mean(axis=-1, keepdims=True)
            # An empty selection would "fit" with rmse 0: nothing of this view constrains anything.
            if not np.any(m > 0):
                raise InputError("mask selects no pixel (every weight is 0)", field=f"masks[{i}]")
            # A pixel of weight 0 never enters a residual: its value may be anything, NaN/Inf
            # included (an HDR capture's dead or clipped pixels), and is set to 0, so that no
            # product with its weight is NaN. Where a pixel carries weight, a value that is not
            # finite in the fit's float type is an error.
            with np.errstate(over="ignore"):  # a value beyond the float type's range is the error below
                tc = np.asarray(np.where(m > 0, t, 0.0), dtype=dtype)
            bad = ~np.isfinite(tc)
            if np.any(bad):
                where = "where the mask gives weight" if given[-1] else "no mask, so every pixel weighs 1"
                big = " or beyond the range of " + np.dtype(dtype).name if np.any(bad & np.isfinite(t)) else ""
                raise InputError(
                    f"target holds {int(bad.sum())} NaN/Inf value(s){big} ({where}); give those pixels weight 0 in a mask to fit the rest",
                    field=f"targets[{i}]",
                )
            tg.append(jnp.asarray(tc))
            wt.append(m)
        ps = []
        for i, (s, m) in enumerate(zip(scenes, wt, strict=True)):
            gp = view_pass(s) if passes is None else passes[i]
            # Where the object is not seen the render is the environment alone, which no material
            # parameter changes: a view without the object (where the mask selects) says nothing.
            seen = np.asarray(gp.hits.mask).any(axis=0) & (m[..., 0] > 0)
            if not np.any(seen):
                where = " where the mask selects" if given[i] else ""
                raise InputError(f"the object covers no pixel of this view{where}", field=f"scenes[{i}]")
            ps.append(gp)
        return cls(tuple(scenes), tuple(ps), tuple(tg), tuple(jnp.asarray(m, dtype) for m in wt), _textures(scenes))

    @property
    def model(self) -> str:
        return self.scenes[0].model

    @property
    def num_residuals(self) -> int:
        """Number of residual entries that carry weight (masked pixels x 3 channels)."""
        return int(sum(float(np.sum(np.asarray(w) > 0)) * 3 for w in self.weights))

    def texture(self, i: int):
        """View ``i``'s prepared cube map, or ``None`` (prepared inside every render)."""
        return None if self.textures is None else self.textures[i]

    def renders(self, material, nuisance: dict | None = None) -> tuple[Float[Array, "H W 3"], ...]:
        """Per view the ``(H, W, 3)`` image (with the ``nuisance`` exposure and pose, :mod:`fitting.nuisance`)."""
        if nuisance:
            return tuple(
                jnp.stack(render_planes(s, material, nuisance, gp, self.texture(i)), axis=-1)
                for i, (s, gp) in enumerate(zip(self.scenes, self.passes, strict=True))
            )
        return tuple(
            diffenv.render(s, material, gp, self.texture(i)) for i, (s, gp) in enumerate(zip(self.scenes, self.passes, strict=True))
        )

    def residuals(
        self, material, nuisance: dict | None = None
    ) -> tuple[tuple[Float[Array, "H W"], Float[Array, "H W"], Float[Array, "H W"]], ...]:
        """Per view the three channel planes of ``sqrt(weight) * (render - target)``, ``(H, W)`` each.

        Channel planes (:func:`diffenv.render_planes`), not ``(H, W, 3)`` images: XLA runs them
        several times faster (see ``benchmarks/render_speed.py``). ``nuisance``: exposure and
        pose (:func:`fitting.nuisance.render_planes`).
        """
        out = []
        for i, (s, gp, t, w) in enumerate(zip(self.scenes, self.passes, self.targets, self.weights, strict=True)):
            planes = render_planes(s, material, nuisance, gp, self.texture(i))
            sw = jnp.sqrt(w[..., 0])
            out.append(tuple(sw * (pl - t[..., c]) for c, pl in enumerate(planes)))
        return tuple(out)

    def downsample(self, factor: int, spp: int | None = None) -> "Problem":
        """The same problem at ``1/factor`` resolution (box-filtered targets and masks, new passes).

        Each camera becomes ``(H // factor, W // factor)`` (a remainder of rows or columns is
        dropped); a coarse pixel's weight is the minimum of its fine pixels' (a pixel touching the
        masked region is masked). ``spp`` (if given) caps every camera's samples per pixel (same
        seed). ``factor == 1`` with no camera above ``spp`` returns ``self``.
        """
        if factor == 1 and (spp is None or all(s.camera.spp <= spp for s in self.scenes)):
            return self
        scenes, tg, wt = [], [], []
        for s, t, w in zip(self.scenes, self.targets, self.weights, strict=True):
            H, W = s.camera.height // factor, s.camera.width // factor
            cam = s.camera.with_size(W, H) if factor > 1 else s.camera
            if spp is not None and cam.spp > spp:
                cam = cam.with_spp(spp)
            scenes.append(dataclasses.replace(s, camera=cam))
            tt = np.asarray(t)[: H * factor, : W * factor].reshape(H, factor, W, factor, 3).mean(axis=(1, 3))
            ww = np.asarray(w)[: H * factor, : W * factor].reshape(H, factor, W, factor, 1).min(axis=(1, 3))
            tg.append(jnp.asarray(tt, t.dtype))
            wt.append(jnp.asarray(ww, w.dtype))
        return Problem(tuple(scenes), tuple(view_pass(s) for s in scenes), tuple(tg), tuple(wt), self.textures)


def _textures(scenes) -> tuple:
    """One prepared texture per view; views that share an environment (and filter/edges) share it."""
    cache, out = {}, []
    for s in scenes:
        key = (id(s.envmap), s.filter, s.edges)
        if key not in cache:
            cache[key] = _prepare(s)
        out.append(cache[key])
    return tuple(out)


_prepare = exported.filter_jit(diffenv.prepare_texture)
