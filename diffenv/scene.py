"""The scene file format (JSON): cameras, one object, the environment, model, parameters, options.

Example::

    {
      "model": "fresnel",
      "params": {"eta": 0.667, "bias": 0.1, "scale": 0.9, "power": 2.0},
      "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40,
                 "width": 64, "height": 64},
      "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1},
      "envmap": {"procedural": "studio", "size": 64},
      "render": {"filter": "bilinear", "edges": "seamless", "tir": "reflect", "interfaces": 1}
    }

``"cameras": [...]`` (a list of camera objects, each optionally with ``"image"`` and
``"mask"`` file names) may replace ``"camera"``: one view per camera. Paths are relative to the
scene file. Geometry types: ``sphere`` (center, radius), ``torus`` (center, axis, major,
minor), ``plane`` (point, normal, extent), ``mesh`` (path, smooth, backend, scale,
translate). Environment: ``folder`` (+ optional ``prefix``), ``files`` (face name -> path),
``cross``, ``equirect`` (+ ``size``), or ``procedural`` (``studio``/``checker``/``ramp``, +
``size``); ``linear: true`` decodes sRGB.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from .camera import Camera
from .cubemap import CubeMap
from .environments import ENVIRONMENTS, procedural_envmap
from .errors import InputError
from .geometry import Mesh, Plane, Sphere, Torus
from .materials import make_params
from .optics import Light
from .render import Scene

__all__ = ["SceneFile", "load_scene", "parse_scene"]

_NUMBER = (int, float)


class _Reader:
    """Typed access to a JSON object with errors naming the file and the field."""

    def __init__(self, obj, path, prefix):
        self.path, self.prefix = path, prefix
        if not isinstance(obj, dict):
            raise InputError(f"expected an object, got {type(obj).__name__}", path=path, field=prefix or "(top level)")
        self.obj = obj

    def field(self, name):
        return f"{self.prefix}.{name}" if self.prefix else name

    def check_keys(self, allowed):
        unknown = sorted(set(self.obj) - set(allowed))
        if unknown:
            raise InputError(f"unknown field(s) {unknown}; allowed: {sorted(allowed)}", path=self.path, field=self.prefix or "(top level)")

    def err(self, name, msg):
        return InputError(msg, path=self.path, field=self.field(name))

    def get(self, name, kind, default=dataclasses.MISSING):
        if name not in self.obj:
            if default is dataclasses.MISSING:
                raise self.err(name, "missing required field")
            return default
        v = self.obj[name]
        if v is None and default is None:
            return None
        if kind == "number":
            if isinstance(v, bool) or not isinstance(v, _NUMBER) or not np.isfinite(v):
                raise self.err(name, f"expected a number, got {v!r}")
            return float(v)
        if kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.err(name, f"expected an integer, got {v!r}")
            return v
        if kind == "vec3":
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, _NUMBER) and not isinstance(x, bool) for x in v)):
                raise self.err(name, f"expected a list of 3 numbers, got {v!r}")
            return [float(x) for x in v]
        if kind == "str":
            if not isinstance(v, str):
                raise self.err(name, f"expected a string, got {v!r}")
            return v
        if kind == "bool":
            if not isinstance(v, bool):
                raise self.err(name, f"expected true or false, got {v!r}")
            return v
        if kind == "path":
            if not isinstance(v, str):
                raise self.err(name, f"expected a file path string, got {v!r}")
            return (Path(self.path).parent / v) if self.path is not None else Path(v)
        if kind == "object":
            return _Reader(v, self.path, self.field(name))
        if kind == "list":
            if not isinstance(v, list):
                raise self.err(name, f"expected a list, got {type(v).__name__}")
            return v
        raise AssertionError(kind)


@dataclasses.dataclass(frozen=True)
class SceneFile:
    """A loaded scene file: one :class:`Scene` per camera, the parameters, and per-view files.

    Attributes:
        path: the scene file (or ``None``).
        scenes: list of :class:`Scene`, one per camera.
        params: the model's parameter pytree (from ``"params"``, defaults where absent).
        has_params: whether the file gave ``"params"``.
        images: per view, the target image path or ``None``.
        masks: per view, the mask path or ``None``.
    """

    path: Path | None
    scenes: list
    params: object
    has_params: bool
    images: list
    masks: list

    @property
    def scene(self) -> Scene:
        return self.scenes[0]

    @property
    def model(self) -> str:
        return self.scenes[0].model


def _camera(r: _Reader, in_list: bool):
    keys = {"eye", "target", "up", "fov_y", "width", "height", "spp", "seed"}
    if in_list:
        keys |= {"image", "mask"}
    r.check_keys(keys)
    # _with_field: Camera's own errors (zero-length up, eye == target, width 0, ...) name the
    # field but not the file; add the scene file so the message names both.
    cam = _with_field(
        lambda: Camera.look_at(
            r.get("eye", "vec3"),
            r.get("target", "vec3", [0.0, 0.0, 0.0]),
            r.get("up", "vec3", [0.0, 1.0, 0.0]),
            r.get("fov_y", "number", 45.0),
            r.get("width", "int"),
            r.get("height", "int"),
            spp=r.get("spp", "int", 1),
            seed=r.get("seed", "int", 0),
        ),
        r.path,
        r.prefix,
    )
    image = r.get("image", "path", None) if in_list else None
    mask = r.get("mask", "path", None) if in_list else None
    return cam, image, mask


def _with_field(fn, path, field):
    try:
        return fn()
    except InputError as e:
        if e.path is None:
            raise InputError(str(e), path=path) from None
        raise


def _geometry(r: _Reader):
    kind = r.get("type", "str")
    if kind == "sphere":
        r.check_keys({"type", "center", "radius"})
        return _with_field(lambda: Sphere(r.get("center", "vec3", [0.0, 0.0, 0.0]), r.get("radius", "number")), r.path, "geometry")
    if kind == "torus":
        r.check_keys({"type", "center", "axis", "major", "minor"})
        return _with_field(
            lambda: Torus(
                r.get("center", "vec3", [0.0, 0.0, 0.0]),
                r.get("axis", "vec3", [0.0, 1.0, 0.0]),
                r.get("major", "number"),
                r.get("minor", "number"),
            ),
            r.path,
            "geometry",
        )
    if kind == "plane":
        r.check_keys({"type", "point", "normal", "extent"})
        return _with_field(
            lambda: Plane(
                r.get("point", "vec3", [0.0, 0.0, 0.0]), r.get("normal", "vec3", [0.0, 1.0, 0.0]), r.get("extent", "number", None)
            ),
            r.path,
            "geometry",
        )
    if kind == "mesh":
        r.check_keys({"type", "path", "smooth", "backend", "scale", "translate"})
        import trimesh

        mpath = r.get("path", "path")
        if not mpath.is_file():
            raise r.err("path", f"mesh file not found: {mpath}")
        try:
            tm = trimesh.load(mpath, force="mesh")
        except Exception as exc:
            raise r.err("path", f"cannot read mesh {mpath} ({type(exc).__name__}: {exc})") from None
        tm = tm.copy()
        tm.apply_scale(r.get("scale", "number", 1.0))
        tm.apply_translation(r.get("translate", "vec3", [0.0, 0.0, 0.0]))
        # _with_field: an unknown backend is reported by Mesh without the scene file.
        return _with_field(
            lambda: Mesh.from_trimesh(tm, smooth=r.get("smooth", "bool", True), backend=r.get("backend", "str", "auto"), source=mpath),
            r.path,
            "geometry",
        )
    raise r.err("type", f"expected one of ['sphere', 'torus', 'plane', 'mesh'], got {kind!r}")


def _envmap(r: _Reader):
    sources = [k for k in ("folder", "files", "cross", "equirect", "procedural") if k in r.obj]
    if len(sources) != 1:
        raise InputError(f"give exactly one of folder, files, cross, equirect, procedural; got {sources}", path=r.path, field=r.prefix)
    src = sources[0]
    linear = r.get("linear", "bool", False)
    if src == "folder":
        r.check_keys({"folder", "prefix", "linear"})
        return CubeMap.from_folder(r.get("folder", "path"), prefix=r.get("prefix", "str", None), linear=linear)
    if src == "files":
        r.check_keys({"files", "linear"})
        files = r.get("files", "object")
        return CubeMap.from_files({k: files.get(k, "path") for k in files.obj}, linear=linear)
    if src == "cross":
        r.check_keys({"cross", "linear"})
        return CubeMap.from_cross(r.get("cross", "path"), linear=linear)
    # A face size below 1 would build an empty cube map: reject it here, naming the field.
    size = r.get("size", "int", None)
    if size is not None and size < 1:
        raise r.err("size", f"must be a positive integer, got {size}")
    if src == "equirect":
        r.check_keys({"equirect", "size", "linear"})
        return CubeMap.from_equirect(r.get("equirect", "path"), size, linear=linear)
    r.check_keys({"procedural", "size"})
    kind = r.get("procedural", "str")
    if kind not in ENVIRONMENTS:
        raise r.err("procedural", f"expected one of {list(ENVIRONMENTS)}, got {kind!r}")
    return procedural_envmap(64 if size is None else size, kind)


def _light(r: _Reader):
    kind = r.get("type", "str", "directional")
    if kind == "point":
        r.check_keys({"type", "position", "color"})
        return Light(r.get("position", "vec3"), r.get("color", "vec3", [1.0, 1.0, 1.0]), "point")
    if kind == "directional":
        r.check_keys({"type", "direction", "color"})
        return Light(r.get("direction", "vec3"), r.get("color", "vec3", [1.0, 1.0, 1.0]), "directional")
    raise r.err("type", f"expected 'point' or 'directional', got {kind!r}")


def parse_scene(obj: dict, path: str | os.PathLike | None = None, *, overrides: dict | None = None) -> SceneFile:
    """Build a :class:`SceneFile` from a parsed JSON object (see the module docstring).

    ``overrides`` may replace render options (``filter``, ``edges``, ``tir``, ``interfaces``,
    ``max_bounces``, ``exit``, ``lod``) and camera settings (``spp``, ``width``, ``height``).
    """
    path = Path(path) if path is not None else None
    r = _Reader(obj, path, "")
    r.check_keys({"model", "params", "camera", "cameras", "geometry", "envmap", "render", "lights", "comment"})
    model = r.get("model", "str")
    has_params = "params" in r.obj
    params = make_params(model, r.obj.get("params"), source=path) if has_params else make_params(model, None, source=path)
    if ("camera" in r.obj) == ("cameras" in r.obj):
        raise InputError("give exactly one of 'camera' or 'cameras'", path=path, field="camera")
    if "camera" in r.obj:
        views = [_camera(r.get("camera", "object"), False)]
    else:
        lst = r.get("cameras", "list")
        if not lst:
            raise r.err("cameras", "expected at least one camera")
        views = [_camera(_Reader(c, path, f"cameras[{i}]"), True) for i, c in enumerate(lst)]
    geometry = _geometry(r.get("geometry", "object")) if "geometry" in r.obj else None
    envmap = _envmap(r.get("envmap", "object"))
    opts = r.get("render", "object", None)
    ro = {}
    if opts is not None:
        opts.check_keys({"filter", "edges", "tir", "interfaces", "max_bounces", "exit", "lod"})
        for k in ("filter", "edges", "tir", "exit"):
            if k in opts.obj:
                ro[k] = opts.get(k, "str")
        for k in ("interfaces", "max_bounces"):
            if k in opts.obj:
                ro[k] = opts.get(k, "int")
        if "lod" in opts.obj:
            ro["lod"] = opts.get("lod", "number", None)
    lights = tuple(_light(_Reader(x, path, f"lights[{i}]")) for i, x in enumerate(r.get("lights", "list", [])))
    overrides = dict(overrides or {})
    cam_over = {k: overrides.pop(k) for k in ("spp", "width", "height") if overrides.get(k) is not None}
    ro.update({k: v for k, v in overrides.items() if v is not None})
    scenes = []
    for cam, _, _ in views:
        if "width" in cam_over or "height" in cam_over:
            cam = cam.with_size(cam_over.get("width", cam.width), cam_over.get("height", cam.height))
        if "spp" in cam_over:
            cam = cam.with_spp(cam_over["spp"])
        scenes.append(_with_field(lambda cam=cam: Scene(cam, geometry, envmap, model, lights=lights, **ro), path, "scene"))
    return SceneFile(path, scenes, params, has_params, [v[1] for v in views], [v[2] for v in views])


def read_json(path: str | os.PathLike, what: str = "file"):
    """Parse a JSON file; a missing file or invalid JSON is an :class:`InputError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", path=path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}", path=path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ({e})", path=path) from None


def load_scene(path: str | os.PathLike, **overrides) -> SceneFile:
    """Load and validate a scene file; errors are :class:`InputError` naming the file and the field."""
    return parse_scene(read_json(path, "scene file"), Path(path), overrides=overrides)
