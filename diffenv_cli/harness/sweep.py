"""What the render and fit sweeps share: the test scene's truth and camera, box downsampling, knob lists."""

from __future__ import annotations

import dataclasses

import numpy as np

import diffenv

__all__ = ["EYE", "FOV", "TRUTH", "box_downsample", "camera", "one_at_a_time", "scaled_sizes"]

# Dispersion parameters of the sweeps' sphere (off the global eta scan's 0.01 grid).
TRUTH = {"eta": [0.6613, 0.6718, 0.6839], "bias": 0.1, "scale": 0.9, "power": 2.0}
EYE = (0.0, 0.5, 4.0)
FOV = 40.0


def camera(size: int, spp: int = 1, seed: int = 0) -> diffenv.Camera:
    """A ``size x size`` camera at :data:`EYE` looking at the origin (+Y up, :data:`FOV` degrees vertical)."""
    return diffenv.Camera.look_at(EYE, (0, 0, 0), (0, 1, 0), FOV, size, size, spp=spp, seed=seed)


def box_downsample(img: np.ndarray, size: int) -> np.ndarray:
    """Box-downsample a square ``(N, N, C)`` image to ``(size, size, C)``: the mean of each ``N/size`` block.

    ``size`` must divide ``N`` (a ``ValueError`` from the reshape otherwise); ``size == N`` returns a copy.
    """
    f = img.shape[0] // size
    return img.reshape(size, f, size, f, img.shape[-1]).mean(axis=(1, 3))


def scaled_sizes(s: int, factors) -> tuple:
    """``s`` times each factor, rounded, at least 8, without duplicates, ascending."""
    return tuple(sorted({max(8, int(round(s * f))) for f in factors}))


def one_at_a_time(base, knobs) -> list:
    """Copies of the dataclass ``base`` with one field changed each.

    ``knobs``: ``(knob, field, values, name format)`` per knob; a value equal to the base's own is
    skipped (the base row stands for it). The copy's ``name`` is ``format.format(value)``, or
    ``"KNOB v1,v2,..."`` for a ``None`` format (tuple values joined by commas); its ``knob`` is ``knob``.
    """
    out = []
    for knob, field, values, fmt in knobs:
        for v in values:
            if v != getattr(base, field):
                name = f"{knob} " + ",".join(map(str, v)) if fmt is None else fmt.format(v)
                out.append(dataclasses.replace(base, name=name, knob=knob, **{field: v}))
    return out
