"""Test configuration: float64 everywhere (finite-difference checks need it), test data paths."""

import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# Small synthetic data that ships with the tests (made by tests/data/make_test_data.py; see its README).
DATA = Path(__file__).resolve().parent / "data"
# Large real third-party data, outside the repository (a clone does not have it). The environment
# variable DIFFENV_SHARED_DATA names another folder for it; point it at a missing folder to check
# that the "shared" test variants skip cleanly.
SHARED = Path(os.environ.get("DIFFENV_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
SKYBOX = SHARED / "skybox_yokohama"
MESHES = SHARED / "meshes"


SHARED_SKYBOX = SKYBOX / "256"
SHARED_TEAPOT = MESHES / "utah_teapot_solid.stl"
# Which data sets the data-driven tests run on: the shipped ones always; the real ones only where
# present. Absent real data is not collected at all (rather than skipped), so that a clone's
# default run skips only on missing optional tools; the run's header says what was left out.
DATA_SETS = {
    "skybox_dir": {"shipped": DATA / "skybox", "shared": SHARED_SKYBOX},
    "teapot_path": {"shipped": DATA / "teapot_like.ply", "shared": SHARED_TEAPOT},
}
_PRESENT = {"skybox_dir": (SHARED_SKYBOX / "posx.png").is_file(), "teapot_path": SHARED_TEAPOT.is_file()}


def pytest_report_header(config):
    missing = [str(v["shared"]) for k, v in DATA_SETS.items() if not _PRESENT[k]]
    return f"shared real data: {'absent (' + ', '.join(missing) + '): those variants are not collected' if missing else 'present'}"


def pytest_generate_tests(metafunc):
    """Parametrise ``skybox_dir`` (a folder of six PNG faces posx ... negz) and ``teapot_path`` (a
    closed, watertight, non-convex teapot mesh, +Z up).

    "shipped": the 32 px synthetic skybox and the 800-triangle teapot-like PLY in tests/data
    (always present). "shared": the real Yokohama skybox (256 px faces) and the Utah teapot STL
    (9438 triangles) from the shared data, where present.
    """
    for name, sets in DATA_SETS.items():
        if name in metafunc.fixturenames:
            ids = ["shipped"] + (["shared"] if _PRESENT[name] else [])
            metafunc.parametrize(name, [sets[i] for i in ids], ids=ids)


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
