"""The dielectric model against Mitsuba 3's path tracer (optional: skipped without Mitsuba).

A glass sphere in a smooth environment map: diffenv's ``dielectric`` with two interfaces is the
expected value of a path tracer's smooth ``dielectric`` BSDF lit by an ``envmap`` emitter, so it
must agree with Mitsuba's ``path`` integrator within its Monte Carlo noise. The noise is
measured from two renders with different seeds; the lat-long image goes to Mitsuba as it is and
to diffenv through ``CubeMap.from_equirect`` (the mappings agree, docs/conventions.md §2.9), and
a skybox render of both measures the floor left by the two resamplings. An RGB eta is one
Mitsuba render per channel at that channel's index. Two other models (one interface; the
lecture's glass with two interfaces) must fail the same comparison, so it can fail.

Running it needs ``pip install mitsuba`` (the ``mitsuba`` extra) and a libLLVM >= 16 for Dr.Jit's
LLVM backend (Debian: ``apt-get install libllvm19``); ``DRJIT_LIBLLVM_PATH`` names the library,
else the usual library folders are searched.
"""

from __future__ import annotations

import glob
import os
import re

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import diffenv
from diffenv.materials import Dielectric


def _find_libllvm():
    found = {}
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"):
        for p in glob.glob(os.path.join(d, "libLLVM*.so*")):
            m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(p))
            if m and int(m.group(1)) >= 16:
                found.setdefault(int(m.group(1)), os.path.realpath(p))
    return found[max(found)] if found else None


@pytest.fixture(scope="module")
def mi():
    if "DRJIT_LIBLLVM_PATH" not in os.environ and _find_libllvm():
        os.environ["DRJIT_LIBLLVM_PATH"] = _find_libllvm()  # read when drjit is imported
    try:
        import mitsuba
    except ImportError as e:  # not installed, or Dr.Jit cannot load
        pytest.skip(f"Mitsuba 3 is not importable ({e}; pip install mitsuba): agreement test skipped")
    try:
        mitsuba.set_variant("llvm_ad_rgb")
    except Exception as e:  # no libLLVM: Dr.Jit's LLVM backend cannot start
        pytest.skip(f"Mitsuba's llvm_ad_rgb variant is unavailable ({str(e).splitlines()[0]}); apt-get install libllvm19")
    return mitsuba


EYE, FOV, N, SPP = (0.0, 0.5, 4.0), 40.0, 20, 4096
render = eqx.filter_jit(diffenv.render)


def latlong(H=128):
    """A smooth RGB environment as a lat-long image ``(H, 2H, 3)`` (rows and columns as in conventions.md §2.9)."""
    v = np.arange(H) / (H - 1)
    u = (np.arange(2 * H) + 0.5) / (2 * H)
    th, ph = np.meshgrid(np.pi * v, 2 * np.pi * u, indexing="ij")
    x, y, z = np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)
    return np.stack(
        [0.5 + 0.4 * x * y + 0.1 * z + 0.3 * np.maximum(y, 0) ** 4, 0.5 + 0.3 * np.sin(2 * x + z), 0.4 + 0.2 * y + 0.2 * x * z], -1
    )


def mitsuba_render(mi, image, ior, seed, sphere=True):
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 64},
        "sensor": {
            "type": "perspective",
            "fov": FOV,
            "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=EYE, target=(0, 0, 0), up=(0, 1, 0)),
            "film": {"type": "hdrfilm", "width": N, "height": N, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": SPP},
        },
        "env": {"type": "envmap", "bitmap": mi.Bitmap(image.astype(np.float32))},
    }
    if sphere:
        # Mitsuba states the inverse of diffenv's eta (conventions.md §3.3).
        scene["sphere"] = {
            "type": "sphere",
            "center": [0, 0, 0],
            "radius": 1.0,
            "bsdf": {"type": "dielectric", "int_ior": ior, "ext_ior": 1.0},
        }
    return np.asarray(mi.render(mi.load_dict(scene), seed=seed, spp=SPP), np.float64)


@pytest.mark.parametrize(
    "eta",
    [
        pytest.param(1 / 1.5, id="glass"),
        pytest.param((1 / 1.45, 1 / 1.5, 1 / 1.56), id="rgb", marks=pytest.mark.slow),  # ~30 s: three chains to compile
        pytest.param(1.25, id="less-dense"),
    ],
)
def test_sphere_agrees_with_mitsuba_within_its_noise(mi, eta):
    image = latlong()
    env = diffenv.CubeMap.from_equirect(image, 64)
    # 8x8 stratified samples per pixel: Mitsuba's box filter averages over the pixel (with 4x4 the
    # quadrature error at the less dense sphere's TIR ring, where F has a square-root kink, is
    # about three times the Monte Carlo noise).
    cam = diffenv.Camera.look_at(EYE, (0, 0, 0), (0, 1, 0), FOV, N, N, spp=64)
    etas = np.broadcast_to(np.asarray(eta, float), (3,))

    def mts(seed):
        return np.stack([mitsuba_render(mi, image, 1 / etas[c], seed)[..., c] for c in range(3)], -1)

    m1, m2 = mts(1), mts(2)
    mean, noise = (m1 + m2) / 2, (m1 - m2) / 2  # noise has the variance of mean's error
    hit = np.asarray(eqx.filter_jit(diffenv.geometry_pass)(diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric")).hits.mask)
    interior = binary_erosion(hit.all(axis=0), iterations=1)  # away from the silhouette
    sky = np.asarray(render(diffenv.Scene(cam, None, env, "skybox"))) - mitsuba_render(mi, image, 1.0, 3, sphere=False)
    floor = float(np.sqrt(np.mean(sky**2)))  # the resampling floor (and Mitsuba's background noise)
    sigma = float(np.sqrt(np.mean(noise[interior] ** 2)))

    def rms(img):
        return float(np.sqrt(np.mean((img - mean)[interior] ** 2)))

    sc = diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric", interfaces=2, max_bounces=8)
    got = np.asarray(render(sc, Dielectric(jnp.asarray(eta, float))))
    bias = np.abs(np.mean((got - mean)[interior], axis=0))
    limit = 1.5 * sigma + floor
    one = rms(np.asarray(render(diffenv.Scene(cam, diffenv.Sphere(), env, "dielectric"), Dielectric(jnp.asarray(eta, float)))))
    glass = rms(np.asarray(render(diffenv.Scene(cam, diffenv.Sphere(), env, "glass", interfaces=2), {"eta": jnp.asarray(eta, float)})))
    print(
        f"eta {eta}: {int(interior.sum())} interior pixels, Mitsuba {SPP} spp x 2 seeds; rms(diffenv - mitsuba) {rms(got):.2e}, "
        f"rms noise {sigma:.2e}, skybox floor {floor:.2e}, limit {limit:.2e}; |mean difference| {np.round(bias, 5)}; "
        f"controls: interfaces=1 {one:.2e}, glass interfaces=2 {glass:.2e}"
    )
    assert interior.sum() > 50
    assert rms(got) <= limit
    assert np.all(bias <= 4 * sigma / np.sqrt(interior.sum()) + floor)
    assert one > 3 * limit and glass > 3 * limit, "the comparison must reject the other models"
