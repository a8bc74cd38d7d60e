"""The numpy renderer of benchmarks/scipy_compare.py is diffenv's ``dispersion`` model (issue 13).

The benchmark compares diffenv's fit with scipy's least_squares over that numpy renderer; the
comparison means something only if both render the same images. Here both render small scenes in
float64 (x64 is on for every test, tests/conftest.py) and must agree to rounding. No timing.
"""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np
import pytest

import diffenv

PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "scipy_compare.py"
SIZE = 24
EYES = ((0.0, 0.5, 4.0), (2.8, 0.8, 2.8), (-1.5, -2.0, 2.5))
# The benchmark's truth; and eta > 1 (leaving a denser medium), where rays beyond the critical
# angle undergo total internal reflection and take the reflected colour (conventions.md §4.1),
# with a power and a bias/scale whose Fresnel weight clamps at 1 near the rim.
PARAMS = {
    "truth": (0.66, 0.67, 0.68, 0.1, 0.9, 2.0),
    "tir": (1.25, 1.5, 1.1, 0.3, 1.2, 0.7),
}
# Same formulas in float64: the only differences are rounding (ulps of the ray directions, times
# the face size in texel coordinates, times texel differences <= 1): measured <= 4e-14 here (and
# <= 7e-13 on the 256 px skybox at 96x96). 1e-9 is far above that and far below a modelling
# mistake: on this map, flipped faces, seamless edges or tir="black" move pixels by > 1e-2.
ATOL = 1e-9


def _bench():
    spec = importlib.util.spec_from_file_location("diffenv_benchmarks_scipy_compare", PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench():
    return _bench()


@pytest.fixture(scope="module")
def faces():
    # The rough checker map (colour varies with direction on every face): a lookup error shows.
    return np.asarray(diffenv.procedural_envmap(16, "checker").faces)


@pytest.mark.parametrize("name", PARAMS)
@pytest.mark.parametrize("eye", EYES, ids=["front", "diagonal", "below"])
def test_numpy_renderer_matches_diffenv(bench, faces, eye, name):
    assert faces.dtype == np.float64
    x = np.array(PARAMS[name])
    cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), bench.FOV, SIZE, SIZE)
    scene = diffenv.Scene(cam, diffenv.Sphere(), diffenv.CubeMap.from_faces(faces), "dispersion", filter="bilinear", edges="clamp")
    params = diffenv.Dispersion(eta=tuple(x[:3]), bias=x[3], scale=x[4], power=x[5])
    want = np.asarray(diffenv.render(scene, params))
    view = bench.prepare_view(faces, eye, fov_y=bench.FOV, width=SIZE, height=SIZE)
    got = bench.render(view, x)
    assert want.dtype == got.dtype == np.float64
    # The same pixels hit the sphere (no silhouette pixel is decided differently).
    np.testing.assert_array_equal(view["hit"], np.asarray(diffenv.geometry_pass(scene).hits.mask)[0])
    assert 0 < view["hit"].sum() < SIZE * SIZE
    d = np.sum(view["N"] * view["I"], axis=-1)
    tir = 1 - x[:3, None] ** 2 * (1 - d**2) < 0
    if name == "tir":
        assert tir.any(axis=1).all()  # every channel has TIR pixels: the policy is exercised
    else:
        assert not tir.any()
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)
