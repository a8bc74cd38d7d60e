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
