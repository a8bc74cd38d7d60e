"""Test configuration: float64 everywhere (finite-difference checks need it), shared paths."""

from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SKYBOX = SHARED / "skybox_yokohama"
MESHES = SHARED / "meshes"


@pytest.fixture
def skybox_dir():
    """The real Yokohama skybox (256 px PNG faces) when the shared data is present; skip otherwise."""
    d = SKYBOX / "256"
    if not (d / "posx.png").is_file():
        pytest.skip("shared skybox data not present")
    return d


@pytest.fixture
def teapot_path():
    p = MESHES / "utah_teapot_solid.stl"
    if not p.is_file():
        pytest.skip("shared mesh data not present")
    return p


# Tests measured at 14 s or more each on the 2-core CI machine (almost all of it XLA compile
# time). They run with `-m slow`; the default run keeps the suite within CI's time budget.
HEAVY = {
    "tests/test_fitting_interfaces.py::test_fit_recovers_fresnel_parameters_through_two_interfaces",
    "tests/test_gradients_render.py::test_render_variant_grads_match_fd[fresnel-2-interfaces]",
    "tests/test_fit_cli.py::test_subprocess_exit_code_and_no_traceback",
    "tests/test_fitting.py::test_two_views_fit_jointly",
    "tests/test_gradients_render.py::test_render_grads_match_fd[dispersion]",
    "tests/test_fit_cli.py::test_model_option",
    "tests/test_interfaces.py::test_eta_gradient_is_finite_with_misses_and_internal_tir[tetrahedron]",
    "tests/test_interfaces.py::test_torus_tir_policy_on_trapped_rays",
    "tests/test_interfaces.py::test_mesh_interfaces2_under_jit_vmap_and_transforms",
    "tests/test_gradients_render.py::test_render_variant_grads_match_fd[glass-trilinear-lod]",
    "tests/test_interfaces.py::test_exit_fresnel_multiplies_the_transmitted_part_by_one_minus_w",
    "tests/test_interfaces.py::test_torus_rays_from_inside_find_the_exit",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid in HEAVY:
            item.add_marker(pytest.mark.slow)
