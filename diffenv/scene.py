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
``size``); ``linear: true`` decodes sRGB. ``"targets": {"encoding": "srgb"}`` says the target
images are sRGB-encoded (8-bit photographs): the fit decodes them to linear; the default
``"linear"`` takes their values as they are.

``"params"`` may be left out (the model's defaults); if given it must name every parameter of
the model, each a JSON number or a list of numbers (``"0.6"`` and ``true`` are not numbers).

Ranges (:mod:`diffenv.limits`): points (centres, eye, target, ``translate``, light positions)
``|x| <= 1e6``; sizes (radius, major, minor, extent, mesh ``scale``) in [1e-6, 1e6]; camera
``width``/``height`` at most 16384, ``spp`` at most 4096; environment ``size`` at most 8192;
``max_bounces`` at most 64; and estimated memory within half the machine's.

Every error is an :class:`~diffenv.InputError` naming the scene file and the field as written in
it (``scene.json: cameras[1].up: expected 3 finite numbers, got [0, 1]``); errors about another
file (an image, a mesh) name that file. Keys must be unique within an object.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from .camera import Camera
from .cubemap import CubeMap
from .environments import ENVIRONMENTS, procedural_envmap
from .errors import InputError
from .faces import FACE_NAMES, LECTURE_NAMES
from .geometry import Mesh, Plane, Sphere, Torus
from .jsonfields import FieldReader, is_json_number, json_kind, read_json, relabelled, show_json
from .materials import MODELS, make_params
from .optics import Light
from .render import Scene

__all__ = ["SceneFile", "load_scene", "parse_scene", "read_json"]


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
        target_encoding: how the target images' integer values are encoded: ``"linear"`` (the
            default: values / 255 as they are) or ``"srgb"`` (decoded to linear before fitting,
            e.g. 8-bit photographs). Float images (``.npy``, ``.exr``, ``.hdr``) are linear either way.
        spp_given: per view, whether the file (or an override) set the camera's ``spp`` (the fit
            command uses its own default where it did not).
    """

    path: Path | None
    scenes: list
    params: object
    has_params: bool
    images: list
    masks: list
    target_encoding: str = "linear"
    spp_given: list | None = None

    @property
    def scene(self) -> Scene:
        return self.scenes[0]

    @property
    def model(self) -> str:
        return self.scenes[0].model


def _camera(r: FieldReader, in_list: bool):
    keys = {"eye", "target", "up", "fov_y", "width", "height", "spp", "seed"}
    if in_list:
        keys |= {"image", "mask"}
    r.check_keys(keys)
    args = (
        r.get("eye", "point"),
        r.get("target", "point", [0.0, 0.0, 0.0]),
        r.get("up", "direction", [0.0, 1.0, 0.0]),
        r.get("fov_y", "number", 45.0),
        r.get("width", "int"),
        r.get("height", "int"),
    )
    spp, seed = r.get("spp", "int", 1), r.get("seed", "int", 0)
    # Camera's own errors (ranges, eye == target, up parallel to the view, memory) name
    # "camera.<field>": rename them to this camera's place in the file.
    cam = relabelled(lambda: Camera.look_at(*args, spp=spp, seed=seed), r.path, {"camera": r.prefix})
    image = r.get("image", "path", None) if in_list else None
    mask = r.get("mask", "path", None) if in_list else None
    return cam, image, mask, "spp" in r.obj


_GEOMETRY_FIELDS = {"sphere": "geometry", "torus": "geometry", "plane": "geometry", "mesh": "geometry"}


def _geometry(r: FieldReader):
    kind = r.get("type", "str")
    if kind == "sphere":
        r.check_keys({"type", "center", "radius"})
        center, radius = r.get("center", "point", [0.0, 0.0, 0.0]), r.get("radius", "size")
        return relabelled(lambda: Sphere(center, radius), r.path, _GEOMETRY_FIELDS)
    if kind == "torus":
        r.check_keys({"type", "center", "axis", "major", "minor"})
        center, axis = r.get("center", "point", [0.0, 0.0, 0.0]), r.get("axis", "direction", [0.0, 1.0, 0.0])
        args = (center, axis, r.get("major", "size"), r.get("minor", "size"))
        return relabelled(lambda: Torus(*args), r.path, _GEOMETRY_FIELDS)
    if kind == "plane":
        r.check_keys({"type", "point", "normal", "extent"})
        point, normal = r.get("point", "point", [0.0, 0.0, 0.0]), r.get("normal", "direction", [0.0, 1.0, 0.0])
        args = (point, normal, r.get("extent", "size", None, nullable=True))
        return relabelled(lambda: Plane(*args), r.path, _GEOMETRY_FIELDS)
    if kind == "mesh":
        r.check_keys({"type", "path", "smooth", "backend", "scale", "translate"})
        mpath = r.get("path", "file")
        smooth = r.get("smooth", "bool", True)
        backend = r.get("backend", "str", "auto")
        if backend not in Mesh.backends:
            raise r.err("backend", f"expected one of {list(Mesh.backends)}, got {show_json(backend)}")
        scale = r.get("scale", "size", 1.0)
        translate = r.get("translate", "point", [0.0, 0.0, 0.0])
        # scale and translate are applied after the mesh is cleaned: they never change which
        # triangles survive (Mesh.from_trimesh).
        return relabelled(
            lambda: Mesh.from_file(mpath, smooth=smooth, backend=backend, scale=scale, translate=translate), r.path, _GEOMETRY_FIELDS
        )
    raise r.err("type", f"expected one of ['sphere', 'torus', 'plane', 'mesh'], got {show_json(kind)}")


def _envmap(r: FieldReader):
    sources = [k for k in ("folder", "files", "cross", "equirect", "procedural") if k in r.obj]
    if len(sources) != 1:
        raise InputError(f"give exactly one of folder, files, cross, equirect, procedural; got {sources}", path=r.path, field=r.prefix)
    src = sources[0]
    linear = r.get("linear", "bool", False)
    if src == "folder":
        r.check_keys({"folder", "prefix", "linear"})
        return CubeMap.from_folder(r.get("folder", "folder"), prefix=r.get("prefix", "str", None, nullable=True), linear=linear)
    if src == "files":
        r.check_keys({"files", "linear"})
        files = r.get("files", "object")
        # Face names first (CubeMap.from_files checks them too), so that a misspelt name is not
        # reported as a missing file.
        names = {n.lower() for n in FACE_NAMES + LECTURE_NAMES}
        unknown = sorted(k for k in files.obj if k.lower() not in names)
        if unknown:
            raise r.err("files", f"unknown face name(s) {unknown}; expected {'/'.join(FACE_NAMES)} or {'/'.join(LECTURE_NAMES)}")
        paths = {k: files.get(k, "file") for k in files.obj}
        return relabelled(lambda: CubeMap.from_files(paths, linear=linear), r.path, {"faces": files.prefix})
    if src == "cross":
        r.check_keys({"cross", "linear"})
        return CubeMap.from_cross(r.get("cross", "file"), linear=linear)
    # The loaders check the size first, before reading or allocating (relabelled to this field).
    size = r.get("size", "int", None)
    if src == "equirect":
        r.check_keys({"equirect", "size", "linear"})
        image = r.get("equirect", "file")
        return relabelled(lambda: CubeMap.from_equirect(image, size, linear=linear), r.path, {"size": r.field("size")})
    r.check_keys({"procedural", "size"})
    kind = r.get("procedural", "str")
    if kind not in ENVIRONMENTS:
        raise r.err("procedural", f"expected one of {list(ENVIRONMENTS)}, got {show_json(kind)}")
    return relabelled(lambda: procedural_envmap(64 if size is None else size, kind), r.path, {"size": r.field("size")})


def _light(r: FieldReader):
    kind = r.get("type", "str", "directional")
    if kind == "point":
        r.check_keys({"type", "position", "color"})
        return Light(r.get("position", "point"), r.get("color", "color", [1.0, 1.0, 1.0]), "point")
    if kind == "directional":
        r.check_keys({"type", "direction", "color"})
        return Light(r.get("direction", "direction"), r.get("color", "color", [1.0, 1.0, 1.0]), "directional")
    raise r.err("type", f"expected 'point' or 'directional', got {show_json(kind)}")


# Exponents: pow(x, 0) or a negative power is no material (docs/scene.schema.json says the same).
_POSITIVE_PARAMS = {"power", "shininess"}


def _params(r: FieldReader, model: str):
    """The ``"params"`` object: JSON numbers or lists of numbers only, and every parameter of the model."""
    obj = r.obj.get("params")
    if not isinstance(obj, dict):
        raise r.err("params", f"expected an object of parameter names, got {json_kind(obj)}")
    for k, v in obj.items():
        if k in MODELS[model].names and not (is_json_number(v) or (isinstance(v, list) and v and all(is_json_number(x) for x in v))):
            raise r.err(f"params.{k}", f"expected a number or a list of numbers, got {show_json(v)}")
    params = make_params(model, obj, source=r.path)  # unknown names (checked first), shapes, finiteness
    for k in _POSITIVE_PARAMS & set(obj):
        if obj[k] <= 0:
            raise r.err(f"params.{k}", f"must be > 0 (an exponent), got {show_json(obj[k])}")
    missing = [n for n in MODELS[model].names if n not in obj]
    if missing:
        every = list(MODELS[model].names)
        raise r.err("params", f"missing parameter(s) {missing} of model {model!r}; give all of {every} (or no params for the defaults)")
    return params


TARGET_ENCODINGS = ("linear", "srgb")


def _targets(r: FieldReader) -> str:
    """The ``"targets"`` object: ``{"encoding": "linear" | "srgb"}`` (default linear)."""
    t = r.get("targets", "object", None)
    if t is None:
        return "linear"
    t.check_keys({"encoding"})
    enc = t.get("encoding", "str", "linear")
    if enc not in TARGET_ENCODINGS:
        raise t.err("encoding", f"expected one of {list(TARGET_ENCODINGS)}, got {show_json(enc)}")
    return enc


def _render_options(r: FieldReader):
    opts = r.get("render", "object", None)
    ro = {}
    if opts is None:
        return ro
    opts.check_keys({"filter", "edges", "tir", "interfaces", "max_bounces", "exit", "lod"})
    for k in ("filter", "edges", "tir", "exit"):
        if k in opts.obj:
            ro[k] = opts.get(k, "str")
    if "interfaces" in opts.obj:
        ro["interfaces"] = opts.get("interfaces", "int")
    if "max_bounces" in opts.obj:
        ro["max_bounces"] = opts.get("max_bounces", "int")  # bounded by Scene (diffenv.limits.BOUNCES_MAX)
    if "lod" in opts.obj:
        lod = opts.get("lod", "number", None, nullable=True)
        if lod is not None and lod < 0:
            raise opts.err("lod", f"expected a level of detail >= 0 (or null for the ray footprint), got {show_json(opts.obj['lod'])}")
        ro["lod"] = lod
    return ro


def parse_scene(obj: dict, path: str | os.PathLike | None = None, *, overrides: dict | None = None) -> SceneFile:
    """Build a :class:`SceneFile` from a parsed JSON object (see the module docstring).

    ``overrides`` may replace render options (``filter``, ``edges``, ``tir``, ``interfaces``,
    ``max_bounces``, ``exit``, ``lod``) and camera settings (``spp``, ``width``, ``height``).
    """
    path = Path(path) if path is not None else None
    r = FieldReader(obj, path, "")
    r.check_keys({"model", "params", "camera", "cameras", "geometry", "envmap", "render", "lights", "targets", "comment"})
    r.get("comment", "str", None)
    encoding = _targets(r)
    model = r.get("model", "str")
    if model not in MODELS:
        raise r.err("model", f"unknown model {show_json(model)}; expected one of {sorted(MODELS)}")
    has_params = "params" in r.obj
    params = _params(r, model) if has_params else make_params(model, None, source=path)
    if ("camera" in r.obj) == ("cameras" in r.obj):
        raise InputError("give exactly one of 'camera' or 'cameras'", path=path, field="camera")
    if "camera" in r.obj:
        views = [_camera(r.get("camera", "object"), False)]
    else:
        lst = r.get("cameras", "list")
        if not lst:
            raise r.err("cameras", "expected at least one camera")
        views = [_camera(FieldReader(c, path, f"cameras[{i}]"), True) for i, c in enumerate(lst)]
    geometry = _geometry(r.get("geometry", "object")) if "geometry" in r.obj else None
    envmap = _envmap(r.get("envmap", "object"))
    ro = _render_options(r)
    lights = tuple(_light(FieldReader(x, path, f"lights[{i}]")) for i, x in enumerate(r.get("lights", "list", [])))
    overrides = dict(overrides or {})
    cam_over = {k: overrides.pop(k) for k in ("spp", "width", "height") if overrides.get(k) is not None}
    ro.update({k: v for k, v in overrides.items() if v is not None})
    # The Scene's errors name "scene.<option>": in the file those are the "render" options (or
    # the top-level model and geometry).
    renames = {"scene.model": "model", "scene.geometry": "geometry", "scene.lights": "lights", "scene": "render"}
    scenes = []
    for cam, *_ in views:
        if "width" in cam_over or "height" in cam_over:
            cam = cam.with_size(cam_over.get("width", cam.width), cam_over.get("height", cam.height))
        if "spp" in cam_over:
            cam = cam.with_spp(cam_over["spp"])
        scenes.append(relabelled(lambda cam=cam: Scene(cam, geometry, envmap, model, lights=lights, **ro), path, renames))
    spp_given = ["spp" in cam_over or v[3] for v in views]
    return SceneFile(path, scenes, params, has_params, [v[1] for v in views], [v[2] for v in views], encoding, spp_given)


def load_scene(path: str | os.PathLike, **overrides) -> SceneFile:
    """Load and validate a scene file; errors are :class:`InputError` naming the file and the field."""
    return parse_scene(read_json(path, "scene file"), Path(path), overrides=overrides)
