"""The physically based reference datasets in data/physical (rendered once by Mitsuba 3; no Mitsuba needed here).

data/physical/make_physical.py renders a dispersive N-SF11 glass sphere, a faceted glass blob
and a photo-like sphere (pose 1% off, exposure, noise, 8-bit sRGB) with Mitsuba's path tracer.
diffenv's ``dielectric`` model with ``interfaces=2`` is the expected value of that path tracer,
so at the true eta (1/n per channel) its render must agree with the targets to within what the
targets and the comparison themselves carry, and a wrong eta must not.

The tolerance. On the object's interior (pixels whose centre ray hits it, eroded by one pixel:
the silhouette's partial coverage is left out) the RMS of ``diffenv - target`` has these
independent parts, each recorded or measured, never fitted:

- ``sigma_mc``: the targets' Monte Carlo noise per pixel (truth.json ``mc_noise_object``: the
  generator's second render with other seeds);
- ``sigma_f``: the resampling floor, diffenv's cube map against Mitsuba's lat-long lookup
  (truth.json ``resampling_floor_per_view``: a skybox of both, RMS over the image);
- ``sigma_q``: diffenv's own pixel sampling (a ``spp``-sample estimate of the pixel average
  that Mitsuba's box filter integrates). The slow tests render every view at 64 spp with two
  camera seeds, measure it from their difference and compare their mean (``sigma_q / sqrt 2``
  left; about 5e-4 on the spheres, 6e-3 on the faceted blob, whose pixels each see many facets);
  the quick test renders the central 32x32 pixels of one sphere view at 64 spp and allows 1e-3
  (measured 7e-4 over the whole sphere);
- ``sphere_photo`` only: the added noise (truth.json ``noise_sigma``) and the 8-bit
  quantisation (a uniform error of one code step, decoded to linear, over sqrt 12).

The limit is 1.5 x sqrt(sum of squares): an RMS over hundreds of pixels scatters by a few
percent around its expectation, so 1.5 leaves room for the budget's rough parts (the floor is
measured on the background, where the environment is magnified; the blob's chain of 24
internal reflections ends with the TIR policy's guess for the light still inside) without
hiding a model error. Measured (diffenv at 2 x 64 spp): sphere 2.1e-3 and 1.9e-3 against limits
3.4e-3 and 3.0e-3; blob 7.5e-3 and 8.2e-3 against 1.0e-2 and 1.1e-2; photo 1.01e-2 against
1.5e-2. Every channel's 1/n shifted by 0.01 (about the whole R-to-B spread, 0.0099) gives 2.5e-2
to 1e-1, and must fail the same limit.

An RGB eta is one path per channel, so each channel is rendered with its own scalar eta (one
compiled program for all three, as Mitsuba rendered one channel per index).
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_erosion

import diffenv
from diffenv.errors import InputError
from diffenv.images import linear_to_srgb, read_image, srgb_to_linear
from diffenv.materials import Dielectric
from diffenv.scene import parse_scene

PHYS = Path(__file__).resolve().parents[1] / "data" / "physical"
DATASETS = ("sphere_glass", "mesh_glass", "sphere_photo")
LIMIT_FACTOR = 1.5
WRONG = 0.01  # the shift of every channel's eta that must fail
render = eqx.filter_jit(diffenv.render)


@functools.lru_cache(maxsize=None)
def _dataset(name):
    """(scene file object, truth, SceneFile at the true pose, target encoding) of a dataset."""
    folder = PHYS / name
    obj = json.loads((folder / "scene.json").read_text())
    truth = json.loads((folder / "truth.json").read_text())
    given = dict(obj)
    encoding = given.pop("targets", {}).get("encoding", "linear")  # sphere_photo's (the loader may not know the key yet)
    if given["geometry"]["type"] == "sphere":
        given["geometry"] = {"type": "sphere", **truth["pose"]}  # the true pose, not the believed one
    return obj, truth, parse_scene(given, folder / "scene.json"), encoding


def _target(name, view):
    obj, truth, sf, encoding = _dataset(name)
    img = read_image(sf.images[view], linear=encoding == "srgb")
    return img


def _interior(scene):
    cam = scene.camera.with_spp(1)
    hit = np.asarray(scene.geometry.intersect(*cam.rays()).mask)[0]
    return binary_erosion(hit, iterations=1, border_value=1)


# These renders run for seconds (tens of thousands of rays through two interfaces), unlike most
# of the suite's programs: they are compiled with XLA's full CPU pipeline, not the cheap one that
# conftest.py sets for the rest (measured: 8x faster to run, about as fast to compile).
_FULL_OPT = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}
_RENDERS: dict = {}


def _rgb(scene, eta):
    """The render at the RGB ``eta`` (channel c refracts with eta[c]: the same as channel c of a
    render at the scalar eta[c], tests/test_dielectric.py), one compiled program per scene."""
    if id(scene) not in _RENDERS:  # the entry keeps the scene alive: its id is not reused
        _RENDERS[id(scene)] = (scene, jax.jit(lambda e: render(scene, Dielectric(e)), compiler_options=_FULL_OPT))
    return np.asarray(_RENDERS[id(scene)][1](jnp.asarray(np.asarray(eta, dtype=float))))


def _quantisation_sigma(target_linear):
    """Per-pixel RMS of the 8-bit sRGB rounding in linear units: one code step decoded, over sqrt 12."""
    s = np.round(linear_to_srgb(target_linear) * 255.0) / 255.0
    step = srgb_to_linear(np.clip(s + 0.5 / 255, 0, 1)) - srgb_to_linear(np.clip(s - 0.5 / 255, 0, 1))
    return step / math.sqrt(12)


def _budget(name, view, interior, target, sigma_q):
    """The expected RMS of diffenv - target on ``interior`` (see the module docstring)."""
    _, truth, _, encoding = _dataset(name)
    parts = [truth["mc_noise_object"], truth["resampling_floor_per_view"][view], sigma_q, truth["noise_sigma"]]
    if encoding == "srgb":
        parts.append(float(np.sqrt(np.mean(_quantisation_sigma(target)[interior] ** 2))))
    return float(np.sqrt(np.sum(np.square(parts))))


def _model(name, scene, eta):
    """What the target shows at ``eta``: exposure applied; an 8-bit photo also saturates at 1."""
    _, truth, _, encoding = _dataset(name)
    img = truth["exposure"] * _rgb(scene, eta)
    return np.clip(img, 0.0, 1.0) if encoding == "srgb" else img


def _rms(d, mask):
    return float(np.sqrt(np.mean(d[mask] ** 2)))


# -- layout -------------------------------------------------------------------------------------


def test_size_within_one_megabyte():
    files = [p for p in PHYS.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    apparent = sum(p.stat().st_size for p in files)
    on_disk = sum(getattr(p.stat(), "st_blocks", math.ceil(p.stat().st_size / 4096) * 8) * 512 for p in files)
    assert apparent <= 1_000_000, f"data/physical holds {apparent} bytes"
    assert on_disk <= 1 << 20, f"data/physical takes {on_disk} bytes on disk (du)"


@pytest.mark.parametrize("name", DATASETS)
def test_dataset_layout_and_truth(name):
    folder = PHYS / name
    obj = json.loads((folder / "scene.json").read_text())
    truth = json.loads((folder / "truth.json").read_text())
    assert obj["model"] == truth["model"] == "dielectric" and "params" not in obj
    assert obj["render"]["interfaces"] == 2
    assert obj["envmap"]["equirect"] == "../env/sky.npy", "one environment, shared by all datasets"
    assert len(obj["cameras"]) == 2
    for cam in obj["cameras"]:
        path = folder / cam["image"]
        assert path.is_file()
        if path.suffix == ".npy":
            img = np.load(path)
            assert img.dtype == np.float32 and img.shape == (cam["height"], cam["width"], 3) and np.all(np.isfinite(img))
        else:
            assert truth["encoding"].startswith("srgb") and obj["targets"] == {"encoding": "srgb"}
            raw = read_image(path, channels=None)
            assert raw.shape == (cam["height"], cam["width"], 3)
    # eta is 1/n per channel, n from the glass's Sellmeier formula at the stated wavelengths.
    lam2 = (np.asarray(truth["wavelengths_nm"]) / 1000.0) ** 2
    B, C = np.asarray(truth["sellmeier"]["B"]), np.asarray(truth["sellmeier"]["C_um2"])
    n = np.sqrt(1 + np.sum(B * lam2[:, None] / (lam2[:, None] - C), axis=1))
    np.testing.assert_allclose(truth["ior"], n, rtol=1e-12)
    np.testing.assert_allclose(truth["params"]["eta"], 1.0 / np.asarray(truth["ior"]), rtol=1e-12)
    assert truth["ior"][0] < truth["ior"][1] < truth["ior"][2], "normal dispersion: n grows towards blue"
    assert truth["mitsuba"]["rfilter"] == "box" and truth["mc_noise_object"] > 0


def test_environment_is_hdr_and_shared():
    env = read_image(PHYS / "env" / "sky.npy")
    assert env.shape[1] == 2 * env.shape[0]
    assert env.min() >= 0.019 and env.max() > 1.5, "a photographic range, with a sun above 1"


def test_mesh_is_watertight_with_flat_faces():
    obj = json.loads((PHYS / "mesh_glass" / "scene.json").read_text())
    truth = json.loads((PHYS / "mesh_glass" / "truth.json").read_text())
    assert obj["geometry"] == {"type": "mesh", "path": "blob.ply", "smooth": False}
    mesh = trimesh.load(PHYS / "mesh_glass" / "blob.ply", force="mesh", process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert 200 <= len(mesh.faces) <= 2000 and len(mesh.faces) == truth["pose"]["faces"]
    geometry = diffenv.Mesh.from_file(PHYS / "mesh_glass" / "blob.ply", smooth=False)
    assert geometry.closed and len(geometry.faces) == len(mesh.faces)


def test_photo_pose_exposure_and_loader():
    obj = json.loads((PHYS / "sphere_photo" / "scene.json").read_text())
    truth = json.loads((PHYS / "sphere_photo" / "truth.json").read_text())
    assert obj["geometry"] == {"type": "sphere", **truth["scene_pose"]}
    off = np.linalg.norm(np.subtract(truth["pose"]["center"], truth["scene_pose"]["center"]))
    assert 0.005 < off < 0.03 and truth["pose"]["radius"] != truth["scene_pose"]["radius"]
    assert truth["exposure"] == 0.8 and truth["noise_sigma"] == 0.01
    try:  # the loader is being taught "targets"; until then it must reject it by name
        diffenv.load_scene(PHYS / "sphere_photo" / "scene.json")
    except InputError as e:
        assert "targets" in str(e)


# -- agreement with Mitsuba --------------------------------------------------------------------


def _crop_scene(scene, cam_obj, n, spp):
    """The central ``n x n`` pixels of a camera as a camera of their own (the same rays through the pixel centres)."""
    H = cam_obj["height"]
    assert cam_obj["width"] == H and (H - n) % 2 == 0
    fov = 2 * math.degrees(math.atan(math.tan(math.radians(cam_obj["fov_y"]) / 2) * n / H))
    cam = diffenv.Camera.look_at(cam_obj["eye"], cam_obj["target"], cam_obj["up"], fov, n, n, spp=spp)
    return eqx.tree_at(lambda s: s.camera, scene, cam)


def test_sphere_crop_agrees_with_mitsuba_and_a_wrong_eta_does_not():
    """Quick: the central 32x32 pixels of sphere_glass's first view, at 64 spp.

    To compile in seconds this follows 2 internal reflections instead of the scene's 4 and clamps
    at the cube's face edges instead of blending across them (seamless padding's table takes
    seconds to build for 512^2 faces); in this crop they change the render by 9e-5 and 4e-6 RMS
    (measured against the scene's settings), allowed as 1e-4. sigma_q at 64 spp is allowed as
    1e-3 (measured 7e-4 over the whole sphere; the slow tests measure it).
    """
    name, view, n = "sphere_glass", 0, 32
    obj, truth, sf, _ = _dataset(name)
    given = sf.scenes[view]
    crop = _crop_scene(given, obj["cameras"][view], n, spp=64)
    scene = diffenv.Scene(
        crop.camera, given.geometry, given.envmap, "dielectric", filter=given.filter, edges="clamp", interfaces=2, max_bounces=2
    )
    H = obj["cameras"][view]["height"]
    lo = (H - n) // 2
    target = _target(name, view)[lo : lo + n, lo : lo + n]
    interior = _interior(scene)
    eta = np.asarray(truth["params"]["eta"])
    limit = LIMIT_FACTOR * _budget(name, view, interior, target, math.hypot(1e-3, 1e-4))
    got = _rms(_model(name, scene, eta) - target, interior)
    wrong = _rms(_model(name, scene, eta + WRONG) - target, interior)
    print(f"{name} view {view} crop {n}: rms {got:.2e}, limit {limit:.2e}; eta + {WRONG}: {wrong:.2e}")
    assert interior.sum() == n * n
    assert got <= limit
    assert wrong > limit, "the comparison must reject a wrong eta"


@pytest.mark.slow
@pytest.mark.parametrize("view", [0, 1])
@pytest.mark.parametrize("name", DATASETS)
def test_render_agrees_with_mitsuba_and_a_wrong_eta_does_not(name, view):
    """The whole view at 64 spp, two camera seeds (their difference measures sigma_q)."""
    obj, truth, sf, _ = _dataset(name)
    scene = sf.scenes[view]
    cams = [scene.camera.with_spp(64, seed) for seed in (0, 1)]
    target = _target(name, view)
    interior = _interior(scene)
    eta = np.asarray(truth["params"]["eta"])
    a, b = (_model(name, eqx.tree_at(lambda s: s.camera, scene, c), eta) for c in cams)
    sigma_q = _rms(a - b, interior) / 2  # the pixel sampling error left in (a + b) / 2
    mean = (a + b) / 2
    limit = LIMIT_FACTOR * _budget(name, view, interior, target, sigma_q)
    got = _rms(mean - target, interior)
    whole = float(np.sqrt(np.mean((mean - target) ** 2)))
    wrong = _rms(_model(name, eqx.tree_at(lambda s: s.camera, scene, cams[0]), eta + WRONG) - target, interior)
    print(
        f"{name} view {view}: rms {got:.2e} (whole image {whole:.2e}), limit {limit:.2e} (mc {truth['mc_noise_object']:.1e},"
        f" floor {truth['resampling_floor_per_view'][view]:.1e}, sigma_q {sigma_q:.1e}); eta + {WRONG}: {wrong:.2e}"
    )
    assert interior.sum() > 1000
    assert got <= limit
    assert wrong > limit, "the comparison must reject a wrong eta"
