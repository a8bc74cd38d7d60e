"""The WebGL2 viewer page and the GLSL compile-check page, with the cube-map faces embedded as PNG.

Pure string building: no file is written and no browser started (``diffenv view`` does that).
The viewer casts rays with the camera model of :class:`diffenv.Camera` (gluLookAt basis,
``fov_y``, pixel centres). Cube-map faces are uploaded top row first with no flips
(``UNPACK_FLIP_Y_WEBGL = false``) to ``TEXTURE_CUBE_MAP_POSITIVE_X + i``, which is the face rule
of docs/conventions.md section 2. WebGL2 cube maps are always filtered seamlessly, so the viewer
matches ``edges="seamless"``. The page is ``src/viewer.html`` with ``src/check.js`` and
``src/viewer.js`` inlined; the compile check is ``src/check.html``.
"""

from __future__ import annotations

import base64
import html
import json
import math

import numpy as np

from ..errors import InputError
from ..geometry import Mesh, Plane, Sphere, Torus
from ..materials import params_to_dict
from . import sources
from .params import MODEL_CODE, VIEWER_MODELS, viewer_params
from .programs import mesh_programs, raycast_program

__all__ = ["compile_check_html", "data_url", "face_pngs", "viewer_html"]


def face_pngs(cubemap) -> list[bytes]:
    """The six faces as 8-bit RGB PNG files (``round(clip(v, 0, 1) * 255)``), top row first, no flips."""
    import imageio.v3 as iio

    faces = np.asarray(cubemap.faces, dtype=np.float64)
    q = np.round(np.clip(faces, 0.0, 1.0) * 255.0).astype(np.uint8)
    return [iio.imwrite("<bytes>", q[i], extension=".png") for i in range(6)]


def data_url(png: bytes) -> str:
    """A ``data:image/png;base64,...`` URL of PNG bytes."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _config_json(cfg: dict) -> str:
    """``cfg`` as JSON that is safe inside ``<script>`` (no ``</`` can close the element)."""
    return json.dumps(cfg).replace("</", "<\\/")


def _slider_ranges(pbm) -> dict:
    """Slider ranges ``{name: [lo, hi, step]}`` that cover the values in ``pbm``."""
    rng = {"eta": [0.3, 1.5, 0.001], "bias": [-1.0, 1.0, 0.001], "scale": [0.0, 2.0, 0.001], "power": [0.0, 10.0, 0.01],
           "w": [0.0, 1.0, 0.001], "ambient": [0.0, 1.0, 0.001], "diffuse": [0.0, 1.0, 0.001], "specular": [0.0, 1.0, 0.001],
           "shininess": [1.0, 256.0, 0.5]}  # fmt: skip
    for p in pbm.values():
        for k, v in params_to_dict(p).items():
            a = np.asarray(v, dtype=np.float64)
            lo, hi, st = rng[k]
            rng[k] = [min(lo, float(a.min())), max(hi, float(a.max())), st]
    return rng


def _mesh_config(scene, params, alternatives) -> dict:
    """The mesh pass of the page: its programs and the interleaved vertex data (base64 float32)."""
    mv, mf = mesh_programs(scene, params, alternatives)
    g = scene.geometry
    v = np.asarray(g.vertices, np.float64)
    f = np.asarray(g.faces, np.int64)
    vn = np.asarray(g.vertex_normals, np.float64)
    tri = v[f]  # (F, 3 corners, 3)
    geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    geo /= np.maximum(np.linalg.norm(geo, axis=-1, keepdims=True), 1e-300)
    nrm = vn[f] if g.smooth else np.repeat(geo[:, None], 3, axis=1)
    # Per vertex: its position, then the triangle's three corners and three normals (flat).
    flat = np.concatenate([tri.reshape(-1, 9), nrm.reshape(-1, 9)], axis=-1)  # (F, 18)
    inter = np.concatenate([tri, np.repeat(flat[:, None], 3, axis=1)], axis=-1).astype(np.float32)  # (F, 3, 21)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return {
        "vert": mv,
        "frag": mf,
        "data": base64.b64encode(inter.tobytes()).decode("ascii"),
        "count": int(3 * len(f)),
        "center": ((lo + hi) / 2).tolist(),
        "radius": float(np.linalg.norm(hi - lo) / 2),
    }


def _bounds(g, mesh) -> tuple[list | None, float]:
    """The orbit pivot's object centre and a radius for the depth range (``None, 1.0`` without an object)."""
    if isinstance(g, Sphere):
        return np.asarray(g.center).tolist(), float(g.radius)
    if isinstance(g, Torus):
        return np.asarray(g.center).tolist(), float(g.major + g.minor)
    if isinstance(g, Plane):
        return np.asarray(g.point).tolist(), float(g.extent) if math.isfinite(g.extent) else 1.0
    if mesh is not None:
        return mesh["center"], mesh["radius"]
    return None, 1.0


def viewer_html(
    scene,
    params=None,
    *,
    stderr: dict | None = None,
    alternatives: dict | None = None,
    snapshot=None,
    width: int | None = None,
    height: int | None = None,
    flip_face: int | None = None,
    title: str | None = None,
    source: str | None = None,
    check_programs: dict | None = None,
) -> str:
    """One self-contained HTML page (WebGL2) showing the scene's object with the material in its environment.

    Interactive: drag to orbit (around the point of the view axis nearest the object), wheel to
    zoom, a model switch (mirror / glass / fresnel / dispersion / glossy / dielectric / skybox), sliders for
    the parameters, the TIR policy and (closed analytic objects) one or two interfaces. The cube
    map is embedded as six base64 PNG data URLs and uploaded top row first with no flips
    (``UNPACK_FLIP_Y_WEBGL = false``) to ``TEXTURE_CUBE_MAP_POSITIVE_X + i``, ``LINEAR`` (the
    scene's filter) and ``CLAMP_TO_EDGE``. Spheres, tori and planes are ray-cast with the
    diffenv algorithms (:func:`raycast_program`); meshes are rasterised with smooth normals
    (interpolated vertex normals, diffenv's flip rule) and one interface.

    Args:
        scene: a :class:`diffenv.Scene` (camera, object, environment, model, options).
        params: the material of ``scene.model`` (a pytree or dict; defaults where ``None``).
        stderr: standard errors by parameter name, shown next to the values.
        alternatives: ``{model: params}`` for the other models of the switch (see :func:`viewer_params`).
        snapshot: ``None`` for the interactive page, or a list of models (``True``: the scene's
            model): the page renders each at the scene camera into a ``width x height`` canvas
            and writes ``canvas.toDataURL()`` of each, as JSON, into ``<pre id="diffenv-result">``.
        width, height: the snapshot canvas size (default: the camera's).
        flip_face: a test control: upload this face with ``UNPACK_FLIP_Y_WEBGL = true`` (wrong).
        title: the page title.
        source: the file the scene came from (shown in the page).
        check_programs: ``{name: (vertex, fragment)}`` GLSL ES 3.00 programs to compile and link
            in the page; their status and logs go into the result JSON (``"programs"``).

    Raises :class:`InputError` for a mesh with ``interfaces=2`` on a refracting model, an unknown
    snapshot model or a ``flip_face`` outside 0..5.
    """
    if scene.interfaces == 2 and isinstance(scene.geometry, Mesh) and scene.model in ("glass", "fresnel", "dispersion", "dielectric"):
        raise InputError(
            "the viewer rasterises meshes with one interface only (interfaces=2 needs a sphere or torus); use --interfaces 1",
            field="render.interfaces",
        )
    model = scene.model
    pbm = viewer_params(model, params, alternatives)
    cam = scene.camera
    W, H = int(width or cam.width), int(height or cam.height)
    if snapshot is True:
        snapshot = [model]
    if snapshot is not None:
        bad = [m for m in snapshot if m not in VIEWER_MODELS]
        if bad:
            raise InputError(f"unknown model(s) {bad}; expected some of {list(VIEWER_MODELS)}", field="snapshot")
    if flip_face is not None and flip_face not in range(6):
        raise InputError(f"must be a face index 0..5, got {flip_face!r}", field="flip_face")
    vert, frag = raycast_program(scene, params, alternatives=alternatives, uniforms=True)
    g = scene.geometry
    mesh = _mesh_config(scene, params, alternatives) if isinstance(g, Mesh) else None
    center, radius = _bounds(g, mesh)
    filt = {"nearest": "NEAREST", "bilinear": "LINEAR", "trilinear": "LINEAR_MIPMAP_LINEAR"}[scene.filter]
    cfg = {
        "model": model,
        "models": {m: params_to_dict(p) for m, p in pbm.items()},
        "fitted": params_to_dict(pbm[model]),
        "stderr": stderr or {},
        "ranges": _slider_ranges(pbm),
        "camera": {
            "eye": np.asarray(cam.eye, np.float64).tolist(),
            "basis": np.asarray(cam.basis, np.float64).tolist(),
            "tan_half_fov": math.tan(math.radians(cam.fov_y) / 2),
            "fov_y": cam.fov_y,
        },  # fmt: skip
        "object": {
            "center": center,
            "radius": radius,
            "closed": bool(getattr(g, "closed", False)) and mesh is None,
            "kind": type(g).__name__ if g is not None else "none",
        },  # fmt: skip
        "interfaces": int(scene.interfaces),
        "tir": scene.tir,
        "exit": scene.exit,
        "filter": filt,
        "edges": scene.edges,
        "snapshot": snapshot,
        "size": [W, H],
        "flip_face": -1 if flip_face is None else int(flip_face),
        "source": source or "",
        "programs": {"raycast": [vert, frag]},
        "mesh": mesh,
        "check": {k: list(v) for k, v in (check_programs or {}).items()},
        "codes": MODEL_CODE,
    }
    t = title or f"diffenv viewer: {model}"
    # The faces are <img> elements: images in the document hold the load event back until they
    # are decoded, and the page does all its work synchronously in the load handler, so the
    # result is in the DOM when headless Chromium dumps it (no race with asynchronous decoding).
    faces = "\n".join(f'<img id="face{i}" alt="face {i}" src="{data_url(b)}">' for i, b in enumerate(face_pngs(scene.envmap)))
    return sources.fill(
        "viewer.html",
        TITLE=html.escape(t),
        FACES=faces,
        CONFIG=_config_json(cfg),
        CHECK_JS=sources.source("check.js"),
        VIEWER_JS=sources.source("viewer.js"),
    )


def compile_check_html(programs: dict) -> str:
    """A page that compiles and links GLSL ES 3.00 programs ``{name: (vertex, fragment)}`` in WebGL2.

    The result (``{"programs": {name: {"ok", "log"}}}``) goes into ``<pre id="diffenv-result">``.
    """
    cfg = {"check": {k: list(v) for k, v in programs.items()}}
    return sources.fill("check.html", CONFIG=_config_json(cfg), CHECK_JS=sources.source("check.js"))
