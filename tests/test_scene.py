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
    obj = _with(model="glossy", params={"w": 0.5})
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
    ("wrong-type-vec3", _with(camera__eye=[0, 0]), "camera.eye", "3 numbers"),
    ("wrong-type-number", _with(geometry__radius="big"), "geometry.radius", "number"),
    ("wrong-type-bool", _with(geometry__radius=True), "geometry.radius", "number"),
    ("wrong-type-object", _with(camera=[0, 0, 4]), "camera", "object"),
    ("non-positive-radius", _with(geometry__radius=0), "radius", "positive"),
    ("negative-radius", _with(geometry__radius=-1.0), "radius", "positive"),
    ("zero-length-up", _with(camera__up=[0, 0, 0]), "camera.up", "zero length"),
    ("up-parallel-to-view", _with(camera__up=[0, 0, 3]), "camera.up", "parallel"),
    ("eye-equals-target", _with(camera__eye=[0, 0, 0]), "camera.target", "coincide"),
    ("zero-width", _with(camera__width=0), "camera.width", "positive"),
    ("bad-fov", _with(camera__fov_y=180), "camera.fov_y", "180"),
    ("torus-minor-ge-major", _with(geometry={"type": "torus", "major": 1.0, "minor": 1.0}), "torus.minor", "smaller"),
    ("plane-zero-normal", _with(geometry={"type": "plane", "normal": [0, 0, 0]}), "plane.normal", "zero"),
    ("unknown-geometry-type", _with(geometry={"type": "cube"}), "geometry.type", "cube"),
    ("mesh-path-missing", _with(geometry={"type": "mesh", "path": "nope.obj"}), "geometry.path", "nope.obj"),
    ("mesh-bad-backend", _with(geometry={"type": "mesh", "path": "ball.obj", "backend": "cuda"}), "mesh.backend", "cuda"),
    ("unknown-model", _with(model="plastic"), "model", "plastic"),
    ("param-not-used-by-model", _with(model="mirror"), "params", "eta"),
    ("param-wrong-shape", _with(params__eta=[0.6, 0.7]), "params.eta", "shape"),
    ("param-wrong-type", _with(params__eta="glass"), "params.eta", "number"),
    ("two-envmap-sources", _with(envmap={"procedural": "studio", "folder": "env"}), "envmap", "exactly one"),
    ("unknown-procedural", _with(envmap={"procedural": "desert"}), "envmap.procedural", "desert"),
    ("zero-envmap-size", _with(envmap={"procedural": "studio", "size": 0}), "envmap.size", "positive"),
    ("bad-render-option", _with(render__tir="absorb"), "scene.tir", "absorb"),
    ("bad-interfaces", _with(render__interfaces=3), "scene.interfaces", "3"),
    ("interfaces-2-needs-closed", _with(render__interfaces=2, geometry={"type": "plane"}), "scene.interfaces", "closed"),
    ("light-missing-position", _with(lights=[{"type": "point"}]), "lights[0].position", "missing"),
    ("camera-and-cameras", _with(cameras=[{"eye": [1, 0, 0], "width": 4, "height": 4}]), "camera", "exactly one"),
    ("empty-cameras", {**_with(camera=_DELETE), "cameras": []}, "cameras", "at least one"),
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


def test_folder_without_faces_and_missing_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no face files"):
        diffenv.CubeMap.from_folder(tmp_path / "empty")
    with pytest.raises(InputError, match="not found") as e:
        load_scene(_write(tmp_path, _with(envmap={"folder": "nowhere"})))
    assert "nowhere" in str(e.value)
