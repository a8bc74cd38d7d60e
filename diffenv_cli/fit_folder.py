"""A fit folder read and checked: ``scene.json``, one target image per camera, masks, ``truth.json``.

The layer below ``diffenv fit`` (:mod:`diffenv_cli.fit`) that turns a folder into linear float
targets: sRGB-encoded targets (``"targets": {"encoding": "srgb"}``) are decoded, grey or
translucent targets are refused, and every error names the file and field.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

__all__ = ["PHOTO_SPP", "TARGET_NAMES", "FitFolder", "load_folder"]

# Samples per pixel for the cameras of a photograph fit (``"targets": {"encoding": "srgb"}``)
# whose scene file gives no ``spp``: a photo integrates over each pixel, and a point-sampled fit
# of it is biased. Chosen from benchmarks/spp_bias.py (README, "Photographs").
PHOTO_SPP = 16

TARGET_NAMES = ("target.png", "target.exr", "target.hdr", "target.npy", "target.jpg")
_CHANNEL_NAMES = {1: "grey", 2: "grey and alpha", 4: "RGBA"}


def _read_target(path: Path, encoding: str = "linear", scene_path: Path | None = None):
    """A target image as linear RGB ``(H, W, 3)``; grey, grey+alpha or a translucent RGBA is an error
    (a NaN alpha marks a dead pixel: its colour is NaN).

    ``encoding="srgb"`` (the scene file's ``targets.encoding``) decodes an integer image's sRGB
    values to linear; a float image (``.npy``, ``.exr``, ``.hdr``, ``.pfm``) is linear already, so
    asking to decode one is an error naming the scene file's field.
    """
    import numpy as np

    from diffenv import InputError
    from diffenv.images import HDR_SUFFIXES, read_image

    if encoding == "srgb" and path.suffix.lower() in HDR_SUFFIXES + (".npy",):
        raise InputError(
            f"targets.encoding is 'srgb', but {path.name} is a float image (linear already): give 8/16-bit PNG/JPEG targets "
            "or encoding 'linear'",
            path=scene_path,
            field="targets.encoding",
        )
    t = read_image(path, channels=None, linear=encoding == "srgb")
    c = t.shape[-1]
    if c == 4:
        # An opaque alpha carries nothing; a translucent one would weigh pixels, which is a mask's job.
        # A NaN alpha marks a dead pixel (as an HDR capture's may be NaN in every channel): its colour
        # is taken as NaN, which the fit allows only where the mask gives weight 0.
        dead = np.isnan(t[..., 3])
        if not np.all((t[..., 3] >= 1.0) | dead):
            raise InputError(
                "target has an alpha channel that is not opaque everywhere; give the weights as a mask (cameras[i].mask)", path=path
            )
        t = np.where(dead[..., None], np.nan, t[..., :3])
    elif c != 3:
        name = f" ({_CHANNEL_NAMES[c]})" if c in _CHANNEL_NAMES else ""
        raise InputError(f"target has {c} channel{'s' if c != 1 else ''}{name}; expected RGB", path=path)
    return t


def _check_truth(tp: Path, truth) -> None:
    """``truth.json``: an object whose optional ``params`` maps names to numbers or lists of numbers."""
    from diffenv import InputError

    if not isinstance(truth, dict):
        raise InputError(f"expected a JSON object, got {type(truth).__name__}", path=tp)
    params = truth.get("params")
    if "params" in truth and not isinstance(params, dict):
        raise InputError(f"expected an object of parameter names to numbers, got {type(params).__name__}", path=tp, field="params")

    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    for k, v in (params or {}).items():
        if not (number(v) or (isinstance(v, list) and v and all(number(e) for e in v))):
            raise InputError(f"expected a number or a list of numbers, got {json.dumps(v)}", path=tp, field=f"params.{k}")


class FitFolder(NamedTuple):
    """A fit folder read by :func:`load_folder`."""

    scene_file: object  # diffenv.scene.SceneFile
    images: list  # per view the target image's path
    targets: list  # per view (H, W, 3) float64
    masks: list  # per view (H, W, 1) float64, or None
    truth: dict | None  # truth.json, checked


def load_folder(folder: Path) -> FitFolder:
    """Read a fit folder: ``scene.json`` plus one target image per camera (and optional masks).

    Layout: ``scene.json`` with ``"cameras": [{..., "image": "view0.png", "mask": "mask0.png"}]``,
    or with one ``"camera"`` and a ``target.png`` (or .exr/.hdr/.npy) beside it. With sRGB
    targets (photographs) the cameras that give no ``spp`` get :data:`PHOTO_SPP`.

    Raises :class:`diffenv.InputError` naming the file (and field) for: a target that is not RGB
    (grey, grey+alpha, an RGBA image whose alpha is not opaque everywhere: give a mask instead),
    or does not match its camera; a mask that does not match its camera or selects
    no pixel (``cameras[i].mask``); a ``truth.json`` that is not JSON, not an object, or whose
    ``params`` is not an object of names to numbers or lists of numbers. NaN/Inf in a target are
    checked by the fit (:meth:`fitting.Problem.build`): allowed only where the mask's weight is 0.
    """
    import numpy as np

    import diffenv
    from diffenv import InputError
    from diffenv.images import read_image

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("fit folder not found", path=folder)
    scene_path = folder / "scene.json"
    if not scene_path.is_file():
        raise InputError("missing scene file scene.json", path=folder)
    sf = diffenv.load_scene(scene_path)
    images = list(sf.images)
    if len(images) == 1 and images[0] is None:
        found = [folder / n for n in TARGET_NAMES if (folder / n).is_file()]
        if not found:
            raise InputError(f"no target image: give cameras[i].image in scene.json or add one of {list(TARGET_NAMES)}", path=folder)
        images = [found[0]]
    targets, masks = [], []
    for i, (img, msk, sc) in enumerate(zip(images, sf.masks, sf.scenes, strict=True)):
        if img is None:
            raise InputError("missing field 'image' (each camera needs its target image)", path=scene_path, field=f"cameras[{i}].image")
        t = _read_target(img, sf.target_encoding, scene_path)
        H, W = sc.camera.height, sc.camera.width
        if t.shape[:2] != (H, W):
            raise InputError(f"image is {t.shape[1]}x{t.shape[0]} but its camera is {W}x{H}", path=img)
        targets.append(t)
        if msk is not None:
            m = read_image(msk, channels=1)
            if m.shape[:2] != (H, W):
                raise InputError(f"mask is {m.shape[1]}x{m.shape[0]} but its camera is {W}x{H}", path=msk)
            if not np.any(m > 0):
                raise InputError("mask selects no pixel (it is black everywhere)", path=msk, field=f"cameras[{i}].mask")
            masks.append(m)
        else:
            masks.append(None)
    truth = None
    tp = folder / "truth.json"
    if tp.is_file():
        try:
            truth = json.loads(tp.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"invalid JSON ({getattr(e, 'msg', None) or e.reason})", path=tp) from None
        _check_truth(tp, truth)
    if sf.target_encoding == "srgb" and sf.spp_given is not None:
        # Photographs integrate over each pixel: cameras that give no spp are rendered with
        # PHOTO_SPP samples (README, "Photographs": the bias of 1, 4 and 16 spp fits).
        scenes = [
            s if given else dataclasses.replace(s, camera=s.camera.with_spp(PHOTO_SPP))
            for s, given in zip(sf.scenes, sf.spp_given, strict=True)
        ]
        sf = dataclasses.replace(sf, scenes=scenes)
    return FitFolder(sf, images, targets, masks, truth)
