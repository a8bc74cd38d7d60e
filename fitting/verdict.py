"""The verdict on a fit: the images' noise level, and whether the residual is more than noise.

A fit can converge perfectly and still be the wrong model (a single-interface model fitted to a
glass sphere). Its standard errors do not say so: they scale with the residual. What does is the
residual compared with the noise of the images. :func:`estimate_noise` measures that noise from
the targets themselves; :func:`model_verdict` compares the fit's residual RMSE with it.

The estimator (Immerkaer's, "Fast noise variance estimation", 1996, made robust): each channel of
each target is filtered with the 3x3 kernel ``K = [1, -2, 1]^T [1, -2, 1]`` (a second difference
across and down), which cancels every image that is locally linear or quadratic along rows and
columns, and whose response to independent noise of standard deviation ``sigma`` has standard
deviation ``|K| sigma = 6 sigma``. Only windows whose nine pixels are all fitted (weight > 0)
count. The noise is then ``1.4826 * median(|response|) / 6`` over every window, channel and view:
the median absolute value, scaled to a Gaussian's standard deviation, so that the windows that
do see structure (silhouettes, texture edges, cube-face seams: a minority of the pixels) do not
inflate it as they would a mean or an RMS. The minority still shifts the median (by 5-40% on
small renders), so windows on an edge are then dropped, an edge being a Sobel gradient above 3.5
noise levels, and the median taken again (three rounds). Measured on 64x64 renders of a sphere
with added Gaussian noise: within 7% of the truth for sigma 0.005 to 0.05 in a smooth ramp and
the textured studio and checker environments; on 32x32 renders within 20% except the studio at
sigma 0.005, where the texture's own high frequencies are as strong as the noise (2x).

The verdict flags a fit whose residual RMSE exceeds :data:`RATIO_THRESHOLD` (3) times the noise.
Why 3: the right model leaves only the noise, RMSE / noise about ``sqrt((n - p) / n)``, i.e. 1
(its sampling spread is ``1 / sqrt(2 n)``, a few percent even for a 16x16 view); the estimator
is within about 20% on smooth and textured renders (tests/test_fit_verdict.py), and unresolved
texture biases it upwards (the ratio down: the verdict errs towards silence). A ratio of 3 means residual power 9 times the noise power:
at least 8/9 of what is left is structure the model does not produce, far outside the
estimator's error and the mild imperfections of a capture (a slightly wrong exposure or blur
gives ratios of 1.2 to 2), yet below what a wrong light path gives (tens).
The noise used is never below :data:`NOISE_FLOOR`, the quantisation noise of an 8-bit image
(``1 / (255 sqrt(12))``): a noise-free render has an estimate near 0, and a residual of round-off
size is no evidence against the model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

__all__ = ["NOISE_FLOOR", "RATIO_THRESHOLD", "SPP_ADVICE", "advice", "estimate_noise", "model_verdict"]

RATIO_THRESHOLD = 3.0
NOISE_FLOOR = 1.0 / (255.0 * math.sqrt(12.0))
# 1 / Phi^-1(3/4): the median absolute value of a zero-mean Gaussian is 0.6745 sigma.
_MAD_TO_SIGMA = 1.4826
# The kernel's L2 norm: the response to unit white noise has standard deviation 6.
_KERNEL_NORM = 6.0
# Windows whose noise-normalised Sobel gradient exceeds this many noise levels are edges. The
# magnitude of pure noise's 2-D response is Rayleigh: it exceeds 3.5 with probability 0.2%.
_EDGE_CUT = 3.5


def _second_difference(x: Float[np.ndarray, "H W"]) -> Float[np.ndarray, "H-2 W-2"]:
    """``x`` filtered with ``[1,-2,1]^T [1,-2,1]`` on the valid windows (separable: rows, then columns)."""
    rows = x[:, :-2] - 2.0 * x[:, 1:-1] + x[:, 2:]
    return rows[:-2] - 2.0 * rows[1:-1] + rows[2:]


def _sobel(x: Float[np.ndarray, "H W"]) -> Float[np.ndarray, "H-2 W-2"]:
    """The Sobel gradient magnitude of ``x`` on the valid windows, in units of its noise response
    (each component's response to unit white noise has standard deviation ``sqrt(12)``)."""
    dx = x[:, 2:] - x[:, :-2]
    gx = dx[:-2] + 2.0 * dx[1:-1] + dx[2:]
    dy = x[2:] - x[:-2]
    gy = dy[:, :-2] + 2.0 * dy[:, 1:-1] + dy[:, 2:]
    return np.hypot(gx, gy) / math.sqrt(12.0)


def estimate_noise(
    targets: Sequence[Float[ArrayLike, "H W 3"]], weights: Sequence[Float[ArrayLike, "H W 1"]] | None = None
) -> float | None:
    """The noise standard deviation of ``targets`` (per channel value), robustly (module docstring).

    ``weights``: per target ``(H, W)`` or ``(H, W, 1)`` (``None``: every pixel); a window counts
    only where all its nine weights are > 0. Returns ``None`` when fewer than 16 windows count
    (images under 3x3, or masks that leave no full window): too few for a median.
    """
    highs, grads = [], []
    for i, t in enumerate(targets):
        t = np.asarray(t, dtype=np.float64)
        if t.ndim != 3 or t.shape[0] < 3 or t.shape[1] < 3:
            continue
        ok = np.ones(t.shape[:2], bool) if weights is None else np.asarray(weights[i]).reshape(t.shape[:2]) > 0
        # A window counts when all nine of its pixels are fitted (a 3x3 minimum of the mask).
        full = np.ones((t.shape[0] - 2, t.shape[1] - 2), bool)
        for dy in range(3):
            for dx in range(3):
                full &= ok[dy : dy + t.shape[0] - 2, dx : dx + t.shape[1] - 2]
        for c in range(t.shape[2]):
            highs.append(_second_difference(t[..., c])[full])
            grads.append(_sobel(t[..., c])[full])
    r = np.abs(np.concatenate(highs)) if highs else np.zeros(0)
    g = np.concatenate(grads) if grads else np.zeros(0)
    if r.size < 16:
        return None
    sigma = float(_MAD_TO_SIGMA * np.median(r) / _KERNEL_NORM)
    # Edges (silhouettes, texture edges, seams) are what biases the median: drop the windows whose
    # gradient is far above the noise and take the median again. The Sobel and second-difference
    # kernels are orthogonal, so for Gaussian noise their responses are independent: the cut does
    # not bias the noise's own distribution. A few rounds settle (each lowers sigma, a stricter cut).
    for _ in range(3):
        keep = g <= _EDGE_CUT * sigma
        if keep.sum() < max(16, r.size // 4):
            break
        sigma = float(_MAD_TO_SIGMA * np.median(r[keep]) / _KERNEL_NORM)
    return sigma


def model_verdict(rmse: float, noise: float | None, scenes: Sequence | None = None) -> tuple[float | None, str | None]:
    """``(ratio, flag)``: the residual RMSE over the noise (floored at :data:`NOISE_FLOOR`), and a
    sentence when the ratio exceeds :data:`RATIO_THRESHOLD` (else ``None``).

    ``scenes`` (the fitted views, optional) make the sentence's advice fit them
    (:func:`advice`). ``noise`` ``None`` (no estimate) gives ``(None, None)``; a non-finite
    ``rmse`` gives its ratio and no flag (a failed fit says so elsewhere).
    """
    if noise is None or not math.isfinite(noise):
        return None, None
    ratio = float(rmse) / max(float(noise), NOISE_FLOOR)
    if not (math.isfinite(ratio) and ratio > RATIO_THRESHOLD):
        return ratio, None
    return ratio, (
        f"the model does not explain the images: the residual rmse {rmse:.3g} is {ratio:.1f} times the image noise "
        f"{max(float(noise), NOISE_FLOOR):.3g} (more than {RATIO_THRESHOLD:g}x); {advice(scenes)}"
    )


# Below this many samples per pixel a render's pixel-integration error against an area-averaged
# image (a photograph, a path tracer's box-filtered render) can exceed the noise by itself:
# measured on data/physical/sphere_glass (96x96), the true dielectric leaves an rmse of 9.4e-3 at
# 4 spp, 3.4e-3 at 16 and 1.8e-3 at 64 against Monte Carlo noise of 1.3e-3 (README).
SPP_ADVICE = 16


def advice(scenes: Sequence | None) -> str:
    """What to try after a model flag, for these scenes: two interfaces for a closed object traced
    through one; more samples per pixel below :data:`SPP_ADVICE` (the residual may be the render's
    pixel integration, not the model); else another model."""
    tips = []
    if scenes and any(s.interfaces == 1 and getattr(s.geometry, "closed", False) for s in scenes):
        tips.append("interfaces=2 (light through both sides of the closed object)")
    if scenes:
        spp = min(s.camera.spp for s in scenes)
        if spp < SPP_ADVICE:
            tips.append(
                f"more samples per pixel (spp {spp} now; against photographs the pixel integration error alone can exceed the noise)"
            )
    tips.append("another model")
    return "try " + ", or ".join(tips)
