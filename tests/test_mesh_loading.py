"""Mesh loading through trimesh: formats, merged scenes, and clear errors for bad meshes."""

import warnings

import numpy as np
import pytest
import trimesh

import diffenv


def _box():
    return trimesh.creation.box(extents=(1.0, 1.0, 1.0))


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
def test_mesh_formats_load_with_the_same_triangles(tmp_path, ext):
    path = tmp_path / f"box.{ext}"
    _box().export(path)
    m = diffenv.Mesh.from_file(path)
    assert m.faces.shape == (12, 3)
    assert m.watertight
    np.testing.assert_allclose(np.sort(np.asarray(m.vertices), axis=0), np.sort(np.asarray(_box().vertices), axis=0), atol=1e-6)


def test_scene_with_several_geometries_is_merged(tmp_path):
    a = _box()
    b = _box()
    b.apply_translation((3.0, 0.0, 0.0))
    path = tmp_path / "two.glb"
    trimesh.Scene([a, b]).export(path)
    m = diffenv.Mesh.from_file(path)
    assert m.faces.shape == (24, 3)
    assert float(np.asarray(m.vertices)[:, 0].max()) == pytest.approx(3.5)


def test_nan_vertices_are_an_input_error():
    tm = _box()
    v = np.array(tm.vertices)
    v[0, 1] = np.nan
    with pytest.raises(diffenv.InputError, match="non-finite"):
        diffenv.Mesh.from_trimesh(trimesh.Trimesh(v, tm.faces, process=False))


def test_empty_mesh_is_an_input_error():
    with pytest.raises(diffenv.InputError, match="no triangles"):
        diffenv.Mesh.from_trimesh(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int), process=False))


def test_degenerate_triangles_are_dropped_with_a_warning():
    tm = _box()
    v = np.vstack([tm.vertices, [[5.0, 5.0, 5.0], [6.0, 5.0, 5.0]]])
    n = len(tm.vertices)
    faces = np.vstack([tm.faces, [[n, n + 1, n + 1]], [[n, n + 1, n]]])  # zero-area triangles
    with pytest.warns(UserWarning, match="degenerate"):
        m = diffenv.Mesh.from_trimesh(trimesh.Trimesh(v, faces, process=False))
    assert m.faces.shape == (12, 3)


def test_two_interfaces_need_a_watertight_mesh():
    tm = _box()
    open_box = trimesh.Trimesh(tm.vertices, tm.faces[:-2], process=False)
    mesh = diffenv.Mesh.from_trimesh(open_box)
    assert not mesh.watertight
    cam = diffenv.Camera.look_at((0, 0, 3), (0, 0, 0), (0, 1, 0), 40, 4, 4)
    with pytest.raises(diffenv.InputError, match="watertight"):
        diffenv.Scene(cam, mesh, diffenv.procedural_envmap(4), "glass", interfaces=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        diffenv.Scene(cam, mesh, diffenv.procedural_envmap(4), "glass", interfaces=1)  # one interface is fine


# -- garbage files (issue 14: one line naming the file, never "No module named 'charset_normalizer'") -----


@pytest.mark.parametrize(
    "name,content,what",
    [
        (
            "blob.obj",
            np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes(),
            "not a mesh trimesh can read (its obj reader failed)",
        ),
        ("notes.stl", b"these are my notes, not a mesh\n", "no triangles found: not a mesh trimesh can read, or an empty mesh"),
        ("empty.obj", b"", "no triangles found"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\n", "no triangles found"),
        ("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n", "not a mesh trimesh can read"),
        ("bad.glb", b"glTF garbage", "not a mesh trimesh can read (only GLTF 2 is supported"),
        ("mesh.txt", b"v 0 0 0\n", "not a mesh trimesh can read (file_type 'txt' not supported)"),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "non-finite"),
        ("outside.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "mesh"),
    ],
)
def test_unreadable_mesh_file_is_one_line_naming_the_file(tmp_path, name, content, what):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(diffenv.InputError) as e:
        diffenv.Mesh.from_file(tmp_path / name)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / name) + ": "), msg
    assert what in msg and "\n" not in msg and "charset" not in msg, msg


def test_faces_referring_to_missing_vertices_are_an_input_error():
    with pytest.raises(diffenv.InputError, match="refer to vertices outside 0..2"):
        diffenv.Mesh.from_trimesh(trimesh.Trimesh(np.eye(3), [[0, 1, 5]], process=False))


def test_all_vertices_in_one_point_is_an_input_error():
    with pytest.raises(diffenv.InputError, match="no non-degenerate triangles"):
        diffenv.Mesh.from_trimesh(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False))


# -- scale, translate and size limits -------------------------------------------------------------------


def test_scale_and_translate_apply_after_cleaning():
    m = diffenv.Mesh.from_trimesh(_box(), scale=2.0, translate=(1.0, 0.0, 0.0))
    v = np.asarray(m.vertices)
    np.testing.assert_allclose(v.min(0), [0.0, -1.0, -1.0])
    np.testing.assert_allclose(v.max(0), [2.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(m.vertex_normals), np.asarray(diffenv.Mesh.from_trimesh(_box()).vertex_normals))
    assert m.watertight


@pytest.mark.parametrize(
    "kwargs,what",
    [
        (dict(scale=0.0), "mesh.scale: must be a positive finite number"),
        (dict(scale=1e9), "mesh.scale: must be in [1e-6, 1e6]"),
        (dict(translate=(2e6, 0.0, 0.0)), "mesh.translate: coordinates must satisfy |x| <= 1e6"),
        (dict(translate=(0.0, 0.0)), "mesh.translate: expected 3 numbers"),
        (dict(scale=1e-6), "mesh size (bounding-box diagonal) 1.73e-7 after scale is outside the supported [1e-6, 1e6]"),
        (dict(scale=1e6, translate=(1e6, 0.0, 0.0)), "vertex coordinates reach 1.05e6 after scale and translate"),
    ],
)
def test_mesh_scale_translate_and_size_are_bounded(kwargs, what):
    box = _box()
    box.apply_scale(0.1)
    with pytest.raises(diffenv.InputError) as e:
        diffenv.Mesh.from_trimesh(box, **kwargs)
    assert what in str(e.value), str(e.value)


def test_mesh_far_from_the_origin_for_its_size_is_an_input_error():
    tm = _box()
    tm.apply_scale(1e-6)
    tm.apply_translation((1e5, 0.0, 0.0))
    with pytest.raises(diffenv.InputError, match="from the origin, more than 1e\\+10 times its size"):
        diffenv.Mesh.from_trimesh(tm)


# -- cleaning is relative to the mesh size (issue 14: the teapot scaled by 0.12 lost two triangles) ---------

SCALES = [1e-3, 1e-2, 0.12, 1.0, 1e2, 1e3]


@pytest.mark.parametrize("scale", SCALES)
def test_mesh_cleaning_does_not_depend_on_units(teapot_path, scale):
    tm = trimesh.load(teapot_path, force="mesh")
    tm.apply_scale(scale)
    assert tm.is_watertight
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no triangle is dropped as "degenerate"
        mesh = diffenv.Mesh.from_trimesh(tm)
    assert mesh.faces.shape[0] == len(tm.faces) and mesh.watertight


@pytest.mark.parametrize("scale", SCALES)
def test_scene_file_scale_keeps_every_triangle_and_two_interfaces(tmp_path, teapot_path, scale):
    import json
    import shutil

    shutil.copy(teapot_path, tmp_path / teapot_path.name)
    n = len(trimesh.load(teapot_path, force="mesh").faces)
    size = scale * 20.0  # both teapots are about 20 units across their bounding-box diagonal
    scene = {
        "model": "glass",
        "camera": {"eye": [0, -2 * size, 0], "target": [0, 0, 0], "up": [0, 0, 1], "width": 4, "height": 4},
        "geometry": {"type": "mesh", "path": teapot_path.name, "scale": scale, "translate": [scale, 0, 0]},
        "envmap": {"procedural": "studio", "size": 4},
        "render": {"interfaces": 2},
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sf = diffenv.load_scene(tmp_path / "scene.json")  # interfaces=2 accepted: watertight
    mesh = sf.scene.geometry
    assert mesh.faces.shape[0] == n and mesh.watertight
    unscaled = diffenv.Mesh.from_file(teapot_path)
    np.testing.assert_allclose(
        np.asarray(mesh.vertices), np.asarray(unscaled.vertices) * scale + [scale, 0, 0], rtol=1e-12, atol=1e-12 * scale
    )
    np.testing.assert_array_equal(np.asarray(mesh.faces), np.asarray(unscaled.faces))
