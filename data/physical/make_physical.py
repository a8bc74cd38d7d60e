"""Regenerate the physically based reference datasets with Mitsuba 3 (deterministic).

Run from the repository root:  python data/physical/make_physical.py [--force]

Three datasets of a dispersive glass object in a procedural "photographic" environment, each
target rendered once by Mitsuba 3's ``path`` integrator (``llvm_ad_rgb``; the smooth
``dielectric`` BSDF, an ``envmap`` emitter, a box pixel filter so that a pixel is the average
over its area, as a photo integrates it), so that diffenv's ``dielectric`` model with
``interfaces=2`` can be checked against physics rather than against itself:

- ``sphere_glass``: a glass sphere (centre 0, radius 1), two 96x96 views, float32 ``.npy``
  linear targets.
- ``mesh_glass``: a watertight lumpy egg (a subdivided icosahedron displaced radially, 1280 flat
  faces, ``blob.ply``: ``face_normals`` in Mitsuba, ``"smooth": false`` in diffenv, so that both
  shade with the geometric normal), the same two views, float32 ``.npy`` targets.
- ``sphere_photo``: the sphere as a photo: its true pose is about 1% off what scene.json says,
  exposure 0.8, Gaussian noise sigma 0.01 (linear), sRGB-encoded 8-bit PNG targets
  (``"targets": {"encoding": "srgb"}`` in scene.json).

The glass is Schott N-SF11 (dense flint, n_d 1.785, Abbe number 25.7): its index comes from the
Sellmeier formula ``n^2 = 1 + sum_i B_i l^2 / (l^2 - C_i)`` (l in micrometres; Schott's
coefficients) at R 610 nm, G 550 nm, B 465 nm: n = 1.7815, 1.7912, 1.8134, so eta = 0.5613,
0.5583, 0.5514 (diffenv's eta is n_outside / n_inside = 1/n, docs/conventions.md §3.3).
Mitsuba renders each colour channel with that channel's index (``int_ior`` = n_c, ``ext_ior`` =
1) and channel c of render c is kept: one path per channel, as diffenv's RGB eta does.

The environment (``env/sky.npy``, a 128x256 lat-long image, float16 to save space, linear) is
made here procedurally: a sky gradient with clouds and a sun (up to about 3.4), a skyline of
buildings with windows, a paved ground with a road; it is anti-aliased by 4x4 supersampling per
pixel. Mitsuba receives exactly these values (as float32), with the lat-long mapping diffenv
uses (docs/conventions.md §2.9; the same as Mitsuba's); diffenv resamples them into a cube map
of 512^2 faces (``"envmap": {"equirect": "../env/sky.npy", "size": 512}``; at 128^2 the second
resampling costs 1.3e-2 RMS on the background, at 512^2 about 1e-3). The remaining differences
are Monte Carlo noise, the resampling and diffenv's own pixel sampling (``spp``).

Recorded in truth.json besides the truth: the Monte Carlo noise per pixel (``mc_noise``, and
``mc_noise_object`` on the object), measured from a second render of every view with other
seeds at 1/16 of the samples (the difference has 17 times one render's variance); and the
resampling floor (``resampling_floor_per_view``): diffenv's skybox against Mitsuba's envmap alone.
Paths are followed to depth 256 (the blob keeps some light inside for dozens of reflections).

Mitsuba (``pip install mitsuba``, with a libLLVM >= 16 for Dr.Jit's LLVM backend; set
``DRJIT_LIBLLVM_PATH`` or it is searched for) is needed only to regenerate; the datasets are
shipped. Existing datasets are kept unless ``--force`` (``--only NAME`` regenerates one). On 2
cores the whole run takes about 8 minutes (the blob 5 of them). Every random choice is seeded
(Mitsuba's seeds, the photo's noise); a rerun here gives bit-identical renders (another machine
or thread count might change the last float bits of Mitsuba's sums).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

import diffenv  # noqa: E402
from diffenv.images import linear_to_srgb  # noqa: E402

DATASETS = ("sphere_glass", "mesh_glass", "sphere_photo")
ENV_FILE = "sky.npy"
ENV_H = 128  # lat-long rows; width 2 * ENV_H
CUBE_SIZE = 512  # the cube-map faces diffenv resamples the lat-long image into (fine: a small resampling floor)

# Schott N-SF11 Sellmeier coefficients (B_i, C_i in um^2), from Schott's optical glass data sheet.
GLASS = "N-SF11 (Schott dense flint)"
SELLMEIER_B = (1.73759695, 0.313747346, 1.89878101)
SELLMEIER_C = (0.013188707, 0.0623068142, 155.23629)
WAVELENGTHS_NM = (610.0, 550.0, 465.0)

SIZE, FOV = 96, 38.0
EYES = ((0.0, 0.5, 4.0), (2.8, 0.8, 2.8))
SPP = 8192  # Mitsuba samples per pixel of the targets
NOISE_SPP = SPP // 16  # the second render (other seeds) that measures the Monte Carlo noise
MAX_DEPTH = 256  # path length limit: the blob keeps some light inside for dozens of bounces
VARIANT = "llvm_ad_rgb"

# sphere_photo: what is true and what scene.json believes.
TRUE_CENTER, TRUE_RADIUS = (0.01, -0.008, 0.005), 1.01
EXPOSURE, NOISE_SIGMA, NOISE_SEED = 0.8, 0.01, 7

# diffenv's settings in scene.json. A sphere never traps light (the internal angle is the
# refraction angle): 4 internal reflections leave < 2e-4 RMS to 8. The blob needs more.
RENDER = {"interfaces": 2, "filter": "bilinear", "edges": "seamless", "max_bounces": 4}
MESH_RENDER = {"max_bounces": 24}  # light stays inside the faceted blob longer (total internal reflection)
CAMERA_SPP = 4


def sellmeier(wavelength_nm: float) -> float:
    """The glass's refractive index at ``wavelength_nm`` (Sellmeier formula)."""
    l2 = (wavelength_nm / 1000.0) ** 2
    return float(np.sqrt(1.0 + sum(b * l2 / (l2 - c) for b, c in zip(SELLMEIER_B, SELLMEIER_C, strict=True))))


IOR = tuple(sellmeier(w) for w in WAVELENGTHS_NM)


# -- the environment ---------------------------------------------------------------------------


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _hash(*ints):
    """A deterministic pseudo-random number in [0, 1) per integer cell (vectorised)."""
    h = np.zeros(np.broadcast(*ints).shape, np.uint64)
    mult = (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9)
    for k, i in enumerate(ints):
        h = h ^ (np.asarray(i).astype(np.int64).astype(np.uint64) * np.uint64(mult[k]))
        h = (h ^ (h >> np.uint64(31))) * np.uint64(0xBF58476D1CE4E5B9)
    h = h ^ (h >> np.uint64(29))
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def _radiance(d: np.ndarray) -> np.ndarray:
    """Linear RGB radiance along unit directions ``d`` ``(..., 3)`` (y up)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    phi = np.arctan2(x, -z) % (2 * np.pi)  # the lat-long azimuth (u = phi / 2 pi)
    el = np.arcsin(np.clip(y, -1, 1))
    deg = np.degrees
    out = np.zeros(d.shape, np.float64)

    # Sky: horizon haze to zenith blue, soft clouds, the sun and its halo.
    t = np.clip(y, 0, 1) ** 0.6
    horizon, zenith = np.array([0.80, 0.86, 0.95]), np.array([0.16, 0.30, 0.72])
    sky = horizon * (1 - t[..., None]) + zenith * t[..., None]
    cl = (
        np.sin(3 * phi + 4 * el) * np.sin(5 * phi - 2.0 * el + 1.0)
        + 0.6 * np.sin(9 * phi + 11 * el + 2.0) * np.sin(7 * el - 4 * phi)
        + 0.3 * np.sin(17 * phi - 13 * el)
    )
    cloud = _smoothstep(0.25, 0.9, cl) * _smoothstep(0.04, 0.2, y) * (1 - _smoothstep(0.8, 0.98, y))
    sky = sky * (1 - 0.6 * cloud[..., None]) + 0.75 * cloud[..., None] * np.array([1.0, 0.98, 0.95])
    sun_dir = np.array([np.sin(2.3) * np.cos(np.radians(32)), np.sin(np.radians(32)), -np.cos(2.3) * np.cos(np.radians(32))])
    ang = np.arccos(np.clip(d @ sun_dir, -1, 1))
    sun = 2.6 * (1 - _smoothstep(np.radians(3.0), np.radians(4.5), ang)) + 0.5 * np.exp(-ang / np.radians(9))
    sky = sky + sun[..., None] * np.array([1.0, 0.92, 0.78])

    # Ground: paving tiles and a road on a plane 1.5 below the eye, fading to haze at the horizon.
    down = np.minimum(y, -1e-6)
    dist = 1.5 / -down
    px, pz = x * dist, z * dist
    ti, tj = np.floor(px / 0.9), np.floor(pz / 0.9)
    tile = 0.12 + 0.16 * _hash(ti, tj)
    fx, fz = px / 0.9 - ti, pz / 0.9 - tj
    grout = (np.minimum(np.minimum(fx, 1 - fx), np.minimum(fz, 1 - fz)) < 0.06).astype(float)
    ground = (tile * (1 - grout) + 0.05 * grout)[..., None] * np.array([1.0, 0.93, 0.82])
    road = np.abs(px - 1.6) < 1.1
    dash = (np.abs(px - 1.6) < 0.08) & ((pz % 2.0) < 1.0)
    ground = np.where(road[..., None], np.array([0.05, 0.05, 0.055]), ground)
    ground = np.where(dash[..., None], np.array([0.75, 0.72, 0.6]), ground)
    grass = (np.abs(px + 4.0) < 2.0)[..., None] * np.array([0.04, 0.10, 0.03]) * (0.6 + 0.8 * _hash(ti + 7, tj)[..., None])
    ground = np.where((np.abs(px + 4.0) < 2.0)[..., None], grass, ground)
    fog = np.exp(-dist / 25.0)[..., None]
    ground = ground * fog + np.array([0.45, 0.48, 0.52]) * (1 - fog)

    # Skyline: buildings of random widths and heights around the horizon, with window grids.
    n_b = 30
    rng = np.random.default_rng(3)
    widths = rng.uniform(0.5, 1.5, n_b)
    edges_ = np.concatenate([[0], np.cumsum(widths)]) / widths.sum() * 2 * np.pi
    k = np.clip(np.searchsorted(edges_, phi, side="right") - 1, 0, n_b - 1)
    heights = rng.uniform(4, 24, n_b) * (rng.uniform(0, 1, n_b) > 0.15)  # some gaps
    palette = np.array([[0.30, 0.28, 0.26], [0.42, 0.22, 0.15], [0.20, 0.24, 0.30], [0.50, 0.48, 0.44], [0.14, 0.15, 0.17]])
    colour = palette[rng.integers(0, len(palette), n_b)]
    facing = 0.55 + 0.45 * np.cos(phi - 2.3)  # lit towards the sun
    in_b = (deg(el) >= 0) & (deg(el) < heights[k])
    lu = (phi - edges_[k]) / np.radians(3.0)
    lv = deg(el) / 2.6
    wi, wj = np.floor(lu), np.floor(lv)
    win = ((lu - wi) > 0.25) & ((lu - wi) < 0.8) & ((lv - wj) > 0.3) & ((lv - wj) < 0.85) & (deg(el) > 1.0)
    lit = _hash(wi, wj, k) > 0.7
    wall = colour[k] * facing[..., None]
    glass_col = np.where(lit[..., None], np.array([1.1, 0.95, 0.6]), np.array([0.05, 0.07, 0.10]))
    building = np.where(win[..., None], glass_col, wall)
    hills = (deg(el) >= 0) & (deg(el) < 2.5 + 1.5 * np.sin(3 * phi + 1) + np.sin(7 * phi))
    out = np.where((y < 0)[..., None], ground, sky)
    out = np.where(hills[..., None], np.array([0.10, 0.13, 0.09]), out)
    out = np.where(in_b[..., None], building, out)
    return np.clip(out, 0.02, None)


def environment(H: int = ENV_H, ss: int = 4) -> np.ndarray:
    """The lat-long environment ``(H, 2H, 3)`` float16, averaged over ``ss x ss`` samples per pixel (conventions.md §2.9)."""
    W = 2 * H
    o = (np.arange(ss) + 0.5) / ss
    acc = np.zeros((H, W, 3))
    for a in o:
        for b in o:
            u = (np.arange(W) + a) / W
            v = np.clip((np.arange(H) - 0.5 + b) / (H - 1), 0, 1)
            th, ph = np.meshgrid(np.pi * v, 2 * np.pi * u, indexing="ij")
            d = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], -1)
            acc += _radiance(d)
    return (acc / ss**2).astype(np.float16)


# -- the mesh ----------------------------------------------------------------------------------


def blob_mesh() -> trimesh.Trimesh:
    """A watertight lumpy egg: a 3-times subdivided icosahedron (1280 flat faces), displaced radially, tapered and tilted.

    The lumps matter: in a near-spherical faceted body of dense flint, light caught by total
    internal reflection circulates for many bounces (a whispering gallery); the lumps scatter it
    out within about 20 internal reflections (Mitsuba: 0.4% of the light needs more than 24).
    """
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = np.asarray(m.vertices, np.float64)
    x, y, z = v.T
    az = np.arctan2(x, z)
    r = 1 + 0.25 * np.sin(3 * az + 0.5) * (1 - y**2) + 0.1 * (np.sin(2.3 * x + 1) * np.cos(2.9 * y) + np.sin(2.7 * z + 1.9 * y))
    assert r.min() > 0.5, "a radial displacement keeps the surface star-shaped (no self-intersection)"
    v = v * r[:, None]
    v = np.stack([v[:, 0] * (0.92 - 0.12 * v[:, 1]), 1.1 * v[:, 1], v[:, 2] * (0.92 - 0.12 * v[:, 1])], -1)
    rot = trimesh.transformations.rotation_matrix(np.radians(18), [1, 0, 0.4])[:3, :3]
    mesh = trimesh.Trimesh(v @ rot.T, m.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, "the blob must be closed and outward"
    return mesh


# -- Mitsuba -----------------------------------------------------------------------------------


def _find_libllvm():
    found = {}
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"):
        for p in glob.glob(os.path.join(d, "libLLVM*.so*")):
            m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(p))
            if m and int(m.group(1)) >= 16:
                found.setdefault(int(m.group(1)), os.path.realpath(p))
    return found[max(found)] if found else None


def import_mitsuba():
    if "DRJIT_LIBLLVM_PATH" not in os.environ and _find_libllvm():
        os.environ["DRJIT_LIBLLVM_PATH"] = _find_libllvm()  # read when drjit is imported
    import mitsuba as mi

    mi.set_variant(VARIANT)
    return mi


def mitsuba_render(mi, env, shape, eye, ior, spp, seed):
    """One Mitsuba render ``(SIZE, SIZE, 3)`` float64 of ``shape`` (a Mitsuba shape dict or None) with ``int_ior = ior``."""
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": MAX_DEPTH},
        "sensor": {
            "type": "perspective",
            "fov": FOV,
            "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(eye), target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "env": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32))},
    }
    if shape is not None:
        scene["object"] = {**shape, "bsdf": {"type": "dielectric", "int_ior": float(ior), "ext_ior": 1.0}}
    return np.asarray(mi.render(mi.load_dict(scene), seed=seed, spp=spp), np.float64)


def mitsuba_rgb(mi, env, shape, eye, spp, seed):
    """Channel c of a render at channel c's index, for c = R, G, B (one path per channel)."""
    return np.stack([mitsuba_render(mi, env, shape, eye, IOR[c], spp, seed + c)[..., c] for c in range(3)], -1)


def sphere_shape(center, radius):
    return {"type": "sphere", "center": [float(c) for c in center], "radius": float(radius)}


# -- datasets ----------------------------------------------------------------------------------


def _camera(eye, image, spp=CAMERA_SPP):
    """A scene.json camera; ``spp`` ``None`` leaves it out (a photo fit's own default applies)."""
    cam = {"eye": list(map(float, eye)), "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": FOV, "width": SIZE, "height": SIZE}
    if spp is not None:
        cam["spp"] = spp
    cam["image"] = image
    return cam


def _object_mask(dgeom, eye):
    """Pixels whose centre ray hits the object, eroded by one pixel (away from the silhouette)."""
    from scipy.ndimage import binary_erosion

    import diffenv

    cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), FOV, SIZE, SIZE)
    return binary_erosion(np.asarray(dgeom.intersect(*cam.rays()).mask)[0], iterations=1)


_FLOORS: dict = {}


def _resampling_floor(mi, env, eye):
    """RMS over the image of diffenv's skybox (cube map of CUBE_SIZE, 64 spp) minus Mitsuba's environment alone."""
    if eye not in _FLOORS:
        import equinox as eqx

        cube = diffenv.CubeMap.from_equirect(env.astype(np.float64), CUBE_SIZE)
        cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), FOV, SIZE, SIZE, spp=64)
        sky = np.asarray(eqx.filter_jit(diffenv.render)(diffenv.Scene(cam, None, cube, "skybox", filter="bilinear", edges="seamless")))
        ref = mitsuba_render(mi, env, None, eye, 1.0, SPP // 4, 99)
        _FLOORS[eye] = float(np.sqrt(np.mean((sky - ref) ** 2)))
    return _FLOORS[eye]


def _dataset(mi, env, name, shape, geometry, dgeom, *, photo=False, extra=None, pose=None, scene_pose=None, render=None):
    folder = HERE / name
    tmp = HERE / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    for fname, data in (extra or {}).items():
        (tmp / fname).write_bytes(data)
    ext = "png" if photo else "npy"
    scene = {
        "comment": "Rendered by Mitsuba 3 (data/physical/make_physical.py); the truth is in truth.json",
        "model": "dielectric",
        "geometry": geometry,
        "envmap": {"equirect": f"../env/{ENV_FILE}", "size": CUBE_SIZE},
        "render": {**RENDER, **(render or {})},
        # The photo's cameras give no spp: `diffenv fit` renders photographs at PHOTO_SPP.
        "cameras": [_camera(eye, f"view{i}.{ext}", None if photo else CAMERA_SPP) for i, eye in enumerate(EYES)],
    }
    if photo:
        scene["targets"] = {"encoding": "srgb"}
    scale = EXPOSURE if photo else 1.0
    rng = np.random.default_rng(NOISE_SEED)
    noise_views, noise_obj, floors, t0 = [], [], [], time.time()
    for i, eye in enumerate(EYES):
        img = mitsuba_rgb(mi, env, shape, eye, SPP, seed=10 * i + 1)
        # The Monte Carlo noise: a second render with other seeds at SPP / K; the difference has
        # variance sigma^2 (1 + K) per pixel, sigma^2 that of one SPP render.
        K = SPP // NOISE_SPP
        other = mitsuba_rgb(mi, env, shape, eye, NOISE_SPP, seed=10 * i + 1001)
        var = (img - other) ** 2 / (1 + K)
        noise_views.append(scale * float(np.sqrt(var.mean())))
        noise_obj.append(scale * float(np.sqrt(var[_object_mask(dgeom, eye)].mean())))
        floors.append(scale * _resampling_floor(mi, env, eye))
        img = scale * img
        if photo:
            img = img + rng.normal(0.0, NOISE_SIGMA, img.shape)
            q = np.round(linear_to_srgb(img) * 255.0).astype(np.uint8)
            import imageio.v3 as iio

            iio.imwrite(tmp / f"view{i}.png", q, extension=".png", plugin="pillow")
        else:
            np.save(tmp / f"view{i}.npy", img.astype(np.float32))
    truth = {
        "model": "dielectric",
        "params": {"eta": [1.0 / n for n in IOR]},
        "ior": list(IOR),
        "glass": GLASS,
        "sellmeier": {"B": list(SELLMEIER_B), "C_um2": list(SELLMEIER_C)},
        "wavelengths_nm": list(WAVELENGTHS_NM),
        "exposure": scale,
        "pose": pose,
        "scene_pose": scene_pose if scene_pose is not None else pose,
        "noise_sigma": NOISE_SIGMA if photo else 0.0,
        "noise_seed": NOISE_SEED if photo else None,
        "encoding": "srgb-8bit" if photo else "linear-float32",
        "mitsuba": {
            "version": mi.__version__,
            "spp": SPP,
            "max_depth": MAX_DEPTH,
            "variant": VARIANT,
            "rfilter": "box",
            "integrator": "path",
            "bsdf": "dielectric (int_ior = n_c, ext_ior = 1), one render per channel",
        },
        "mc_noise": float(np.sqrt(np.mean(np.square(noise_views)))),
        "mc_noise_per_view": noise_views,
        "mc_noise_object": float(np.sqrt(np.mean(np.square(noise_obj)))),
        "mc_noise_object_per_view": noise_obj,
        "mc_noise_method": f"per-pixel std of one {SPP}-spp render, RMS over the image, from the difference to a second"
        f" render with other seeds at {NOISE_SPP} spp (variance sigma^2 (1 + {SPP // NOISE_SPP})); in target units (after"
        " exposure); mc_noise_object: the same over the pixels whose centre ray hits the object, eroded by one pixel",
        "resampling_floor_per_view": floors,
        "resampling_floor_method": f"RMS over the image of diffenv's skybox (lat-long -> {CUBE_SIZE}^2 cube map, bilinear, seamless,"
        f" 64 spp) minus Mitsuba's envmap alone ({SPP // 4} spp), in target units: the cost of diffenv's resampling",
        "note": "",
    }
    truth.update(NOTES[name])
    (tmp / "scene.json").write_text(json.dumps(scene, indent=2) + "\n")
    (tmp / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    print(
        f"wrote data/physical/{name} ({time.time() - t0:.0f} s; MC noise per pixel {truth['mc_noise']:.2e},"
        f" on the object {truth['mc_noise_object']:.2e})",
        flush=True,
    )


NOTES = {
    "sphere_glass": {"note": "Mitsuba 3 path tracing of an N-SF11 sphere; float32 linear targets"},
    "mesh_glass": {
        "note": "Mitsuba 3 path tracing of an N-SF11 watertight blob (blob.ply, flat faces: face_normals in Mitsuba,"
        " smooth false in diffenv); float32 linear targets"
    },
    "sphere_photo": {
        "note": f"as sphere_glass, but the true sphere (radius {TRUE_RADIUS}, centre {list(TRUE_CENTER)}) is about 1%"
        f" off scene.json's (radius 1 at the origin); exposure {EXPOSURE} (linear), Gaussian noise sigma"
        f" {NOISE_SIGMA} (linear, after exposure), then sRGB-encoded and quantised to 8-bit PNG"
    },
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--force", action="store_true", help="overwrite existing datasets")
    ap.add_argument("--only", choices=DATASETS, action="append", help="regenerate only this dataset (repeatable)")
    args = ap.parse_args(argv)
    only = set(args.only or DATASETS)
    existing = [n for n in (*sorted(only), "env") if (HERE / n).exists()]
    if existing and not args.force:
        sys.exit(f"data/physical: {', '.join(existing)} exist(s); pass --force to regenerate")
    mi = import_mitsuba()
    import jax

    jax.config.update("jax_enable_x64", True)
    t0 = time.time()
    env_dir = HERE / "env"
    env_dir.mkdir(exist_ok=True)
    env = environment()
    np.save(env_dir / ENV_FILE, env)
    env32 = env.astype(np.float32)  # exactly the values diffenv reads
    sphere = {"center": [0.0, 0.0, 0.0], "radius": 1.0}
    if "sphere_glass" in only:
        _dataset(mi, env32, "sphere_glass", sphere_shape((0, 0, 0), 1.0), {"type": "sphere", **sphere}, diffenv.Sphere(), pose=sphere)
    if "mesh_glass" in only:
        _mesh_dataset(mi, env32)
    true = {"center": list(TRUE_CENTER), "radius": TRUE_RADIUS}
    if "sphere_photo" in only:
        _dataset(
            mi,
            env32,
            "sphere_photo",
            sphere_shape(TRUE_CENTER, TRUE_RADIUS),
            {"type": "sphere", **sphere},
            diffenv.Sphere(TRUE_CENTER, TRUE_RADIUS),
            photo=True,
            pose=true,
            scene_pose=sphere,
        )
    print(f"done in {time.time() - t0:.0f} s")


def _mesh_dataset(mi, env32):
    mesh = blob_mesh()
    ply = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=False, include_attributes=False)
    tmp_ply = HERE / ".blob.ply"
    tmp_ply.write_bytes(ply)
    try:
        _dataset(
            mi,
            env32,
            "mesh_glass",
            {"type": "ply", "filename": str(tmp_ply), "face_normals": True},
            {"type": "mesh", "path": "blob.ply", "smooth": False},
            diffenv.Mesh.from_trimesh(mesh, smooth=False),
            render=MESH_RENDER,
            extra={"blob.ply": ply},
            pose={"mesh": "blob.ply", "faces": len(mesh.faces), "scale": 1.0, "translate": [0.0, 0.0, 0.0]},
        )
    finally:
        tmp_ply.unlink()


if __name__ == "__main__":
    main()
