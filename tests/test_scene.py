"""Scene files (diffenv.load_scene) and bad input: every error is an InputError naming file and field."""

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import trimesh

import diffenv
from diffenv import InputError, load_scene
from diffenv.cubemap import FACE_NAMES

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

BASE = {
    "model": "fresnel",
    "params": {"eta": 0.7, "bias": 0.1, "scale": 0.8, "power": 3.0},
    "camera": {"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40, "width": 32, "height": 24},
    "geometry": {"type": "sphere", "center": [0, 0.5, 0], "radius": 1.5},
    "envmap": {"procedural": "studio", "size": 8},
    "render": {"filter": "trilinear", "edges": "seamless", "tir": "black", "interfaces": 1},
}


def _write(tmp_path, obj, name="scene.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


def _with(**changes):
    obj = json.loads(json.dumps(BASE))
    for key, value in changes.items():
        *parents, leaf = key.split("__")
        d = obj
        for k in parents:
            d = d[k]
        if value is _DELETE:
            del d[leaf]
        else:
            d[leaf] = value
    return obj


_DELETE = object()


def _faces(tmp_path, S=8, names=FACE_NAMES, prefix="", folder="env"):
    d = tmp_path / folder
    d.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        iio.imwrite(d / f"{prefix}{n}.png", rng.integers(0, 256, (S, S, 3), dtype=np.uint8))
    return d


# -- valid scenes ---------------------------------------------------------------------------------


def test_load_scene_builds_scene_params_and_options(tmp_path):
    sf = load_scene(_write(tmp_path, BASE))
    assert isinstance(sf, diffenv.SceneFile) and sf.has_params and sf.model == "fresnel"
    s = sf.scene
    assert (s.camera.width, s.camera.height, s.camera.fov_y) == (32, 24, 40.0)
    assert (s.filter, s.edges, s.tir, s.interfaces) == ("trilinear", "seamless", "black", 1)
    np.testing.assert_allclose(np.asarray(s.geometry.center), [0, 0.5, 0])
    assert float(s.geometry.radius) == 1.5
    assert s.envmap.size == 8
    assert isinstance(sf.params, diffenv.Fresnel)
    np.testing.assert_allclose(
        [float(sf.params.eta), float(sf.params.bias), float(sf.params.scale), float(sf.params.power)], [0.7, 0.1, 0.8, 3.0]
    )


def test_missing_params_take_model_defaults(tmp_path):
    sf = load_scene(_write(tmp_path, _with(params=_DELETE)))
    assert not sf.has_params
    assert float(sf.params.eta) == float(diffenv.Fresnel().eta)


def test_example_scene_loads():
    sf = load_scene(EXAMPLES / "sphere.json")
    assert sf.model == "dispersion" and sf.params.eta.shape == (3,)


def test_overrides_replace_camera_size_spp_and_render_options(tmp_path):
    sf = load_scene(_write(tmp_path, BASE), spp=4, width=16, height=8, filter="nearest", edges=None)
    s = sf.scene
    assert (s.camera.width, s.camera.height, s.camera.spp) == (16, 8, 4)
    assert s.filter == "nearest" and s.edges == "seamless"  # None leaves the file's value
    np.testing.assert_array_equal(np.asarray(s.camera.basis), np.asarray(load_scene(_write(tmp_path, BASE)).scene.camera.basis))


def test_cameras_list_gives_one_scene_per_view_with_relative_paths(tmp_path):
    obj = _with(camera=_DELETE)
    obj["cameras"] = [
        {"eye": [0, 0, 4], "width": 8, "height": 8, "image": "views/a.png", "mask": "views/a_mask.png"},
        {"eye": [4, 0, 0], "width": 8, "height": 8},
    ]
    sub = tmp_path / "sub"
    sub.mkdir()
    sf = load_scene(_write(sub, obj))
    assert len(sf.scenes) == 2
    assert sf.images == [sub / "views/a.png", None] and sf.masks == [sub / "views/a_mask.png", None]
    np.testing.assert_allclose(np.asarray(sf.scenes[1].camera.eye), [4, 0, 0])


@pytest.mark.parametrize("prefix", ["", "cm_"])
def test_envmap_from_folder_relative_to_the_scene_file(tmp_path, prefix):
    _faces(tmp_path, prefix=prefix)
    env = {"folder": "env"} if not prefix else {"folder": "env", "prefix": prefix}
    sf = load_scene(_write(tmp_path, _with(envmap=env)))
    assert sf.scene.envmap.size == 8


def test_envmap_from_files_cross_equirect_and_linear(tmp_path):
    d = _faces(tmp_path, names=("right", "left", "top", "bottom", "front", "back"))
    files = {n: f"env/{n}.png" for n in ("right", "left", "top", "bottom", "front", "back")}
    a = load_scene(_write(tmp_path, _with(envmap={"files": files}))).scene.envmap
    lin = load_scene(_write(tmp_path, _with(envmap={"files": files, "linear": True}))).scene.envmap
    assert np.all(np.asarray(lin.faces) <= np.asarray(a.faces) + 1e-15)
    assert np.any(np.asarray(lin.faces) < np.asarray(a.faces) - 0.01)
    cross = a.to_cross("horizontal")
    iio.imwrite(d / "cross.png", np.round(cross * 255).astype(np.uint8))
    b = load_scene(_write(tmp_path, _with(envmap={"cross": "env/cross.png"}))).scene.envmap
    np.testing.assert_array_equal(np.asarray(b.faces), np.asarray(a.faces))
    iio.imwrite(d / "latlong.png", np.full((9, 16, 3), 128, np.uint8))
    e = load_scene(_write(tmp_path, _with(envmap={"equirect": "env/latlong.png", "size": 4}))).scene.envmap
    assert e.size == 4
    np.testing.assert_allclose(np.asarray(e.faces), 128 / 255, atol=1e-12)


def test_geometry_types_torus_plane_and_mesh(tmp_path):
    tor = load_scene(_write(tmp_path, _with(geometry={"type": "torus", "axis": [0, 0, 2], "major": 1.0, "minor": 0.3}))).scene.geometry
    assert isinstance(tor, diffenv.Torus)
    np.testing.assert_allclose(np.asarray(tor.axis), [0, 0, 1])
    pl = load_scene(_write(tmp_path, _with(geometry={"type": "plane", "normal": [0, 1, 0], "extent": 2.0}), "p.json")).scene.geometry
    assert isinstance(pl, diffenv.Plane) and pl.extent == 2.0
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "ball.obj")
    obj = _with(geometry={"type": "mesh", "path": "ball.obj", "scale": 2.0, "translate": [1, 0, 0], "smooth": False, "backend": "jax"})
    mesh = load_scene(_write(tmp_path, obj, "m.json")).scene.geometry
    assert isinstance(mesh, diffenv.Mesh) and not mesh.smooth and mesh.backend == "jax" and mesh.watertight
    v = np.asarray(mesh.vertices)
    np.testing.assert_allclose(np.linalg.norm(v - [1, 0, 0], axis=1), 2.0, atol=1e-6)


def test_lights_are_parsed(tmp_path):
    obj = _with(model="glossy", params=_DELETE)
    obj["lights"] = [{"type": "point", "position": [1, 2, 3], "color": [1, 0.5, 0.25]}, {"direction": [0, 1, 0]}]
    lights = load_scene(_write(tmp_path, obj)).scene.lights
    assert [lt.kind for lt in lights] == ["point", "directional"]
    np.testing.assert_allclose(np.asarray(lights[0].color), [1, 0.5, 0.25])


# -- bad scene files --------------------------------------------------------------------------------

BAD = [
    ("missing-field", _with(camera__eye=_DELETE), "camera.eye", "missing"),
    ("missing-model", _with(model=_DELETE), "model", "missing"),
    ("unknown-top-field", _with(colour=1), "(top level)", "colour"),
    ("unknown-camera-field", _with(camera__fov=30), "camera", "fov"),
    ("unknown-geometry-field", _with(geometry__radius_x=1), "geometry", "radius_x"),
    ("wrong-type-int", _with(camera__width="32"), "camera.width", "integer"),
    ("wrong-type-float-for-int", _with(camera__width=32.5), "camera.width", "integer"),
    ("wrong-type-vec3", _with(camera__eye=[0, 0]), "camera.eye", "3 finite numbers"),
    ("wrong-type-number", _with(geometry__radius="big"), "geometry.radius", "number"),
    ("wrong-type-bool", _with(geometry__radius=True), "geometry.radius", "number"),
    ("wrong-type-object", _with(camera=[0, 0, 4]), "camera", "object"),
    ("non-positive-radius", _with(geometry__radius=0), "radius", "positive"),
    ("negative-radius", _with(geometry__radius=-1.0), "radius", "positive"),
    ("zero-length-up", _with(camera__up=[0, 0, 0]), "camera.up", "zero vector"),
    ("up-parallel-to-view", _with(camera__up=[0, 0, 3]), "camera.up", "parallel"),
    ("eye-equals-target", _with(camera__eye=[0, 0, 0]), "camera.target", "coincide"),
    ("zero-width", _with(camera__width=0), "camera.width", "positive"),
    ("bad-fov", _with(camera__fov_y=180), "camera.fov_y", "180"),
    ("torus-minor-ge-major", _with(geometry={"type": "torus", "major": 1.0, "minor": 1.0}), "geometry.minor", "smaller"),
    ("plane-zero-normal", _with(geometry={"type": "plane", "normal": [0, 0, 0]}), "geometry.normal", "zero"),
    ("unknown-geometry-type", _with(geometry={"type": "cube"}), "geometry.type", "cube"),
    ("mesh-path-missing", _with(geometry={"type": "mesh", "path": "nope.obj"}), "geometry.path", "nope.obj"),
    ("mesh-bad-backend", _with(geometry={"type": "mesh", "path": "ball.obj", "backend": "cuda"}), "geometry.backend", "cuda"),
    ("unknown-model", _with(model="plastic"), "model", "plastic"),
    ("param-not-used-by-model", _with(model="mirror"), "params", "eta"),
    ("param-wrong-shape", _with(params__eta=[0.6, 0.7]), "params.eta", "got 2 numbers"),
    ("param-wrong-type", _with(params__eta="glass"), "params.eta", "number"),
    ("two-envmap-sources", _with(envmap={"procedural": "studio", "folder": "env"}), "envmap", "exactly one"),
    ("unknown-procedural", _with(envmap={"procedural": "desert"}), "envmap.procedural", "desert"),
    ("zero-envmap-size", _with(envmap={"procedural": "studio", "size": 0}), "envmap.size", "positive"),
    ("bad-render-option", _with(render__tir="absorb"), "render.tir", "absorb"),
    ("bad-interfaces", _with(render__interfaces=3), "render.interfaces", "3"),
    ("interfaces-2-needs-closed", _with(render__interfaces=2, geometry={"type": "plane"}), "render.interfaces", "closed"),
    ("light-missing-position", _with(lights=[{"type": "point"}]), "lights[0].position", "missing"),
    ("camera-and-cameras", _with(cameras=[{"eye": [1, 0, 0], "width": 4, "height": 4}]), "camera", "exactly one"),
    ("empty-cameras", {**_with(camera=_DELETE), "cameras": []}, "cameras", "at least one"),
    # issue 14 regressions and the bad-input classes found with it
    ("camera-eye-out-of-range", _with(camera__eye=[0, 0, 1e300]), "camera.eye", "|x| <= 1e6, got [0, 0, 1e300]"),
    ("camera-eye-nan", _with(camera__eye=[0, 0, float("nan")]), "camera.eye", "3 finite numbers, got [0, 0, NaN]"),
    ("camera-width-cap", _with(camera__width=100000), "camera.width", "at most 16384"),
    ("camera-spp-cap", _with(camera__spp=10**6), "camera.spp", "at most 4096"),
    ("camera-seed-negative", _with(camera__seed=-1), "camera.seed", "[0, 4294967295]"),
    ("camera-memory", _with(camera={"eye": [0, 0, 4], "width": 16384, "height": 16384, "spp": 4096}), "camera:", "would need about"),
    ("radius-1e308", _with(geometry__radius=1e308), "geometry.radius", "[1e-6, 1e6], got 1e308"),
    ("centre-1e308", _with(geometry__center=[1e308, 0, 0]), "geometry.center", "|x| <= 1e6"),
    ("centre-nan", _with(geometry__center=[float("nan"), 0, 0]), "geometry.center", "finite"),
    ("torus-major-huge", _with(geometry={"type": "torus", "major": 1e7, "minor": 1.0}), "geometry.major", "[1e-6, 1e6]"),
    ("plane-extent-huge", _with(geometry={"type": "plane", "extent": 1e7}), "geometry.extent", "[1e-6, 1e6]"),
    ("plane-point-huge", _with(geometry={"type": "plane", "point": [0, 1e9, 0]}), "geometry.point", "|x| <= 1e6"),
    ("mesh-scale-zero", _with(geometry={"type": "mesh", "path": "ball.obj", "scale": 0}), "geometry.scale", "positive"),
    ("mesh-scale-huge", _with(geometry={"type": "mesh", "path": "ball.obj", "scale": 1e9}), "geometry.scale", "[1e-6, 1e6]"),
    ("mesh-translate-huge", _with(geometry={"type": "mesh", "path": "ball.obj", "translate": [1e7, 0, 0]}), "geometry.translate", "1e6"),
    ("mesh-path-is-folder", _with(geometry={"type": "mesh", "path": "."}), "geometry.path", "is a folder"),
    ("params-string", _with(params__eta="0.6"), "params.eta", 'got "0.6"'),
    ("params-bool", _with(params__bias=True), "params.bias", "got true"),
    ("params-nan", _with(params__bias=float("nan")), "params.bias", "finite"),
    ("params-empty-list", _with(params__eta=[]), "params.eta", "got []"),
    ("params-nested-list", _with(params__eta=[[0.6, 0.6, 0.6]]), "params.eta", "list of numbers"),
    ("params-null", _with(params=None), "params", "got null"),
    ("params-a-list", _with(params=[0.6]), "params", "got a list"),
    ("params-missing", _with(params={"eta": 0.6, "bias": 0.1}), "params", "missing parameter(s) ['scale', 'power']"),
    ("params-power-zero", _with(params__power=0), "params.power", "> 0"),
    ("envmap-size-huge", _with(envmap={"procedural": "studio", "size": 10**9}), "envmap.size", "at most 8192"),
    ("envmap-size-null", _with(envmap={"procedural": "studio", "size": None}), "envmap.size", "got null"),
    ("envmap-folder-missing", _with(envmap={"folder": "nowhere"}), "envmap.folder", "folder not found"),
    ("envmap-no-source", _with(envmap={"size": 8}), "envmap", "exactly one"),
    ("render-null", _with(render=None), "render", "got null"),
    ("max-bounces-cap", _with(render__max_bounces=10**9), "render.max_bounces", "[0, 64]"),
    ("max-bounces-negative", _with(render__max_bounces=-1), "render.max_bounces", "[0, 64]"),
    ("lod-negative", _with(render__lod=-1), "render.lod", ">= 0"),
    ("light-direction-zero", _with(lights=[{"direction": [0, 0, 0]}]), "lights[0].direction", "zero vector"),
    ("light-colour-negative", _with(lights=[{"direction": [0, 1, 0], "color": [-1, 0, 0]}]), "lights[0].color", ">= 0"),
    ("light-position-huge", _with(lights=[{"type": "point", "position": [1e9, 0, 0]}]), "lights[0].position", "1e6"),
    ("comment-not-a-string", _with(comment=5), "comment", "string"),
    (
        "image-empty-path",
        {**_with(camera=_DELETE), "cameras": [{"eye": [0, 0, 4], "width": 4, "height": 4, "image": ""}]},
        "cameras[0].image",
        "path",
    ),
]


@pytest.mark.parametrize("obj,field,what", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_scene_file_raises_input_error_naming_file_and_field(tmp_path, obj, field, what):
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "ball.obj")
    p = _write(tmp_path, obj, "bad_scene.json")
    with pytest.raises(InputError) as e:
        load_scene(p)
    msg = str(e.value)
    assert "bad_scene.json" in msg, msg
    assert field in msg, msg
    assert what in msg, msg
    assert "\n" not in msg  # one line


def _cameras(*cams):
    return {**_with(camera=_DELETE), "cameras": [dict({"eye": [0, 0, 4], "width": 4, "height": 4}, **c) for c in cams]}


@pytest.mark.parametrize(
    "cams,field,what",
    [
        (({}, {"up": [0, 1]}), "cameras[1].up", "expected a list of 3 finite numbers, got [0, 1]"),
        (({}, {"up": [0, 0, 3]}), "cameras[1].up", "parallel"),
        (({}, {"eye": [0, 0, 0]}), "cameras[1].target", "coincide"),
        (({"fov_y": 200},), "cameras[0].fov_y", "degrees"),
        (({}, {}, {"width": 0}), "cameras[2].width", "positive"),
        (({"width": 16384, "height": 16384, "spp": 4096},), "cameras[0]:", "would need about"),
    ],
)
def test_errors_inside_a_cameras_list_name_the_entry(tmp_path, cams, field, what):
    # Regression (issue 14): Camera's own errors said "camera.up" for every entry of a list.
    with pytest.raises(InputError) as e:
        load_scene(_write(tmp_path, _cameras(*cams)))
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "scene.json") + ": " + field), msg
    assert what in msg and "camera.up" not in msg, msg


def test_a_single_camera_keeps_the_camera_field_name(tmp_path):
    with pytest.raises(InputError, match=r"scene\.json: camera\.up: up vector is parallel"):
        load_scene(_write(tmp_path, _with(camera__up=[0, 0, 1])))


@pytest.mark.parametrize(
    "text,what",
    [
        ("[1, 2]", "(top level): expected an object, got a list"),
        ("", "is empty"),
        ("   \n", "is empty"),
        ('{"model": "glass", "model": "mirror"}', 'the key "model" appears twice'),
        ('{"model": "fresnel", "envmap": {"procedural": "studio", "size": 4, "size": 8}}', 'the key "size" appears twice'),
    ],
)
def test_malformed_scene_text(tmp_path, text, what):
    p = tmp_path / "scene.json"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_scene(p)
    assert str(e.value).startswith(str(p) + ": ") and what in str(e.value), str(e.value)


def test_scene_file_that_is_not_text_or_is_a_folder(tmp_path):
    p = tmp_path / "scene.json"
    p.write_bytes(b"\xff\xfe\x00 binary")
    with pytest.raises(InputError, match="not a text file"):
        load_scene(p)
    with pytest.raises(InputError, match="is a folder, not a scene file"):
        load_scene(tmp_path)


def test_params_must_be_complete_in_a_file_but_not_in_the_api(tmp_path):
    with pytest.raises(InputError) as e:
        load_scene(_write(tmp_path, _with(params={"eta": 0.6})))
    assert "missing parameter(s) ['bias', 'scale', 'power'] of model 'fresnel'" in str(e.value)
    # The Python API keeps the class defaults for missing names (documented in make_params).
    p = diffenv.make_params("fresnel", {"eta": 0.6})
    assert float(p.eta) == 0.6 and float(p.power) == float(diffenv.Fresnel().power)
    # A model without parameters takes an empty object.
    assert isinstance(load_scene(_write(tmp_path, _with(model="mirror", params={}))).params, diffenv.Mirror)


@pytest.mark.parametrize("value", ["0.6", True, None, ["0.6", 0.6, 0.6], {"r": 0.6}])
def test_make_params_rejects_what_is_not_a_number(value):
    # Regression (issue 14): np.asarray("0.6", dtype=float) converts, so "0.6" was accepted.
    with pytest.raises(InputError) as e:
        diffenv.make_params("glass", {"eta": value})
    assert str(e.value).startswith("params.eta: expected a number or a list of numbers"), str(e.value)


# -- parameters as dicts holding tracers (jax.grad through render(scene, {"eta": [e, e, e], ...})) ----------


def _dispersion_scene():
    cam = diffenv.Camera.look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), 40, 6, 6)
    return diffenv.Scene(cam, diffenv.Sphere((0, 0, 0), 1.0), diffenv.procedural_envmap(8), "dispersion")


@pytest.mark.slow  # tracers through scene dicts; the Scene-pytree gradient tests stay in the default run
def test_grad_and_jvp_through_a_dict_with_a_list_of_tracers():
    import jax
    import jax.numpy as jnp

    scene = _dispersion_scene()

    def from_list(e):  # a Python list of tracers inside the traced dict
        return jnp.sum(diffenv.render(scene, {"eta": [e, e * 1.01, e * 1.02], "bias": 0.1, "scale": 0.9, "power": 2.0}))

    def from_pytree(e):
        return jnp.sum(diffenv.render(scene, diffenv.Dispersion(jnp.stack([e, e * 1.01, e * 1.02]), 0.1, 0.9, 2.0)))

    e = jnp.asarray(0.66)
    # Jitted (the list is then a list of tracers at trace time too): eager dispatch is slow.
    assert float(jax.jit(from_list)(e)) == pytest.approx(float(jax.jit(from_pytree)(e)), rel=1e-12)
    g = float(jax.jit(jax.grad(from_list))(e))
    assert g != 0.0 and g == pytest.approx(float(jax.jit(jax.grad(from_pytree))(e)), rel=1e-10)
    jvp = jax.jit(lambda f, x: jax.jvp(f, (x,), (jnp.ones(()),)), static_argnums=0)
    (_, t_list), (_, t_tree) = jvp(from_list, e), jvp(from_pytree, e)
    assert float(t_list) == pytest.approx(float(t_tree), rel=1e-10) and float(t_list) == pytest.approx(g, rel=1e-10)
    # Mixed tuples of tracers and numbers are stacked too; their shape is still checked.
    assert jax.grad(lambda e: jnp.sum(diffenv.make_params("glass", {"eta": (e, 0.5, e)}).eta))(e) == 2.0
    with pytest.raises(InputError, match="params.eta: expected a number or 3 numbers, got 2 numbers"):
        jax.grad(lambda e: jnp.sum(diffenv.make_params("glass", {"eta": [e, e]}).eta))(e)


def test_invalid_json_names_file_line_and_column(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{"model": "mirror",\n  "camera": }')
    with pytest.raises(InputError, match=r"broken\.json.*line 2 column"):
        load_scene(p)


def test_missing_scene_file(tmp_path):
    with pytest.raises(InputError, match=r"nothere\.json.*not found"):
        load_scene(tmp_path / "nothere.json")


def test_unreadable_mesh_file_names_the_mesh(tmp_path):
    (tmp_path / "junk.obj").write_bytes(b"\x00\x01garbage")
    p = _write(tmp_path, _with(geometry={"type": "mesh", "path": "junk.obj"}))
    with pytest.raises(InputError) as e:
        load_scene(p)
    assert "junk.obj" in str(e.value)


# -- bad cube-map images (directly and through a scene file) ----------------------------------------


def _env_scene(tmp_path):
    return _write(tmp_path, _with(envmap={"folder": "env"}))


def test_missing_face_file_names_the_folder_and_the_face(tmp_path):
    d = _faces(tmp_path)
    (d / "negz.png").unlink()
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError) as e:
            call()
        assert str(d) in str(e.value) and "negz" in str(e.value)


def test_missing_face_file_in_a_files_mapping(tmp_path):
    d = _faces(tmp_path)
    files = {n: str(d / f"{n}.png") for n in FACE_NAMES}
    files["posy"] = str(d / "gone.png")
    with pytest.raises(InputError, match=r"gone\.png.*not found"):
        diffenv.CubeMap.from_files(files)
    del files["posy"]
    with pytest.raises(InputError, match=r"faces.*posy"):
        diffenv.CubeMap.from_files(files)


def test_faces_of_different_sizes_are_named(tmp_path):
    d = _faces(tmp_path)
    iio.imwrite(d / "posy.png", np.zeros((4, 4, 3), np.uint8))
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError, match="different sizes") as e:
            call()
        assert "posy.png: 4" in str(e.value) and "posx.png: 8" in str(e.value)


def test_non_square_face_names_the_file(tmp_path):
    d = _faces(tmp_path)
    iio.imwrite(d / "negx.png", np.zeros((8, 6, 3), np.uint8))
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError, match="square") as e:
            call()
        assert "negx.png" in str(e.value) and "6x8" in str(e.value)


def test_wrong_channel_count_names_the_file(tmp_path):
    d = _faces(tmp_path)
    iio.imwrite(d / "posz.png", np.zeros((8, 8, 2), np.uint8))  # grey + alpha
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError, match="channels") as e:
            call()
        assert "posz.png" in str(e.value)


def test_unreadable_image_names_the_file(tmp_path):
    d = _faces(tmp_path)
    (d / "negy.png").write_bytes(b"this is not a png")
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError, match="cannot read image") as e:
            call()
        assert "negy.png" in str(e.value)
        assert "\n" not in str(e.value)


def test_truncated_16_bit_png_is_an_input_error(tmp_path):
    # A file whose header says 16-bit RGB but whose data is cut short.
    d = _faces(tmp_path)
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 8, 8, 16, 2, 0, 0, 0)
    chunk = lambda tag, data: struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)  # noqa: E731
    (d / "posx.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 10)))
    with pytest.raises(InputError, match=r"posx\.png.*cannot read image"):
        diffenv.CubeMap.from_folder(d)


@pytest.mark.parametrize(
    "extra,both",
    [(("right",), ("posx.png", "right.png")), (("posx.jpg",), ("posx.jpg", "posx.png")), (("POSX",), ("POSX.png", "posx.png"))],
)
def test_two_files_for_one_face_are_an_error_naming_both(tmp_path, extra, both):
    # Regression (issue 14): a folder with posx.png and right.png (or posx.jpg) silently used one of them.
    d = _faces(tmp_path)
    for name in extra:
        iio.imwrite(d / (name if "." in name else name + ".png"), np.zeros((8, 8, 3), np.uint8))
    for call in (lambda: diffenv.CubeMap.from_folder(d), lambda: load_scene(_env_scene(tmp_path))):
        with pytest.raises(InputError) as e:
            call()
        assert f"2 files for face posx: {both[0]} and {both[1]}" in str(e.value), str(e.value)


def test_face_files_with_different_prefixes_are_an_error(tmp_path):
    d = _faces(tmp_path, names=FACE_NAMES[:3], prefix="a_")
    _faces(tmp_path, names=FACE_NAMES[3:], prefix="b_")
    with pytest.raises(InputError, match="different prefixes: 'a_' .*'b_'"):
        diffenv.CubeMap.from_folder(d)
    assert diffenv.CubeMap.from_folder(_faces(tmp_path, names=FACE_NAMES[3:], prefix="a_"), prefix="a_").size == 8


def test_files_mapping_giving_a_face_twice(tmp_path):
    d = _faces(tmp_path)
    files = {n: str(d / f"{n}.png") for n in FACE_NAMES}
    files["right"] = files["posx"]
    with pytest.raises(InputError, match="faces: face posx given twice \\(as 'posx' and 'right'\\)"):
        diffenv.CubeMap.from_files(files)


def test_equirect_that_is_not_2_to_1_names_its_size(tmp_path):
    iio.imwrite(tmp_path / "pano.png", np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(InputError) as e:
        load_scene(_write(tmp_path, _with(envmap={"equirect": "pano.png", "size": 4})))
    assert str(e.value) == f"{tmp_path / 'pano.png'}: expected a 2:1 lat-long image (width 2 x height, or 2 x (height - 1)), got 12x10"


def test_folder_without_faces_and_missing_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no face files"):
        diffenv.CubeMap.from_folder(tmp_path / "empty")
    with pytest.raises(InputError, match="not found") as e:
        load_scene(_write(tmp_path, _with(envmap={"folder": "nowhere"})))
    assert "nowhere" in str(e.value)
