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
