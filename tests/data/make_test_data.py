"""Writes the small synthetic test data in this folder: a 32 px cube-map skybox and a teapot-like mesh.

The tests that use the large real third-party data in ``shared/data`` (a night skybox, the Utah
teapot), which a clone does not have, also run on these files, which ship with the repository;
see README.md here. Nothing here is derived from that data.

- ``skybox/{posx,negx,posy,negy,posz,negz}.png``: 32x32 8-bit RGB faces. Every texel is one
  continuous function of direction (a sky gradient, a horizon with hills, fields on the ground, a
  sun near the +X/+Y/+Z corner, smooth "cloud" ripples) evaluated at the texel centre's direction
  through the project's face table (:func:`diffenv.faces.face_st_to_direction`; row r is
  ``t = (r + 0.5)/32``, column c is ``s = (c + 0.5)/32``, no flips), so the faces meet without seams
  as a real skybox's do; the horizon, the sun, the fields and the ripples cross cube edges. +Y is up
  (the OpenGL cube-map convention). The values are stored as they are (no sRGB curve applied).
- ``teapot_like.ply``: a closed (watertight), non-convex binary little-endian PLY mesh, +Z up, 800
  triangles, about the real teapot's size (x -8.7..9.5, y -5.7..5.7, z 0..8.55). A body of revolution
  (foot, belly, a neck groove, lid rim, a knob with a waist) whose horizontal slices are bulged out
  into a spout (+X, rising to lid height) and a handle (-X). It is one latitude/longitude grid with a
  vertex at each pole, so it is closed by construction; the heights never decrease along the profile
  and every horizontal slice is star-shaped about the z axis, so it cannot intersect itself.

Deterministic: no random numbers (every coefficient is written below) and no timestamps (PNG via
imageio/Pillow; PLY via trimesh, whose header holds only a fixed comment). Re-running writes
byte-identical files: checked with ``sha256sum`` before and after a second run. Other numpy, Pillow
or zlib versions could change a texel by one 8-bit level (a last-bit difference in ``sin``) or the
PNG compression; the tests do not depend on the exact bytes.

Run from anywhere: ``python tests/data/make_test_data.py`` (writes next to this file).
"""

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import trimesh

from diffenv.faces import FACE_NAMES, face_st_to_direction

HERE = Path(__file__).resolve().parent
SKY_SIZE = 32

# Smooth ripples: (wave vector, phase, RGB amplitude). Chosen by hand; wave numbers 2-6 per radian
# give a few blobs per face at 32 px (several texels each, so bilinear sampling sees them as smooth).
RIPPLES = [
    ((3.1, 0.7, -1.9), 0.3, (0.05, 0.05, 0.04)),
    ((-1.3, 2.6, 3.4), 1.7, (0.04, 0.03, 0.05)),
    ((4.7, -2.2, 1.1), 4.1, (0.03, 0.04, 0.02)),
    ((-0.6, -4.9, -3.8), 2.2, (0.02, 0.03, 0.03)),
]
SUN = np.array([0.62, 0.48, 0.62]) / np.linalg.norm([0.62, 0.48, 0.62])


def _smoothstep(a, b, x):
    """0 below a, 1 above b, a C1 cubic between (a < b)."""
    u = np.clip((x - a) / (b - a), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def sky_colour(d):
    """RGB in [0, 1] for unit directions ``(..., 3)`` (+Y up); continuous in the direction."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    # The azimuth jumps by 2 pi behind (-Z); whole multiples of it keep the ridge continuous there.
    azimuth = np.arctan2(x, z)
    ridge = 0.06 * np.sin(3.0 * azimuth + 0.4) + 0.035 * np.sin(7.0 * azimuth + 2.1)  # hills on the horizon
    zenith, horizon = np.array([0.18, 0.36, 0.78]), np.array([0.78, 0.82, 0.88])
    sky = horizon + (zenith - horizon) * _smoothstep(0.0, 0.9, y)[..., None]
    ground_near, ground_far = np.array([0.34, 0.30, 0.20]), np.array([0.12, 0.16, 0.10])
    ground = ground_far + (ground_near - ground_far) * _smoothstep(-1.0, 0.0, y)[..., None]
    # Patches of lighter and darker fields, so that the ground (and the whole -Y face) has structure.
    fields = 1.0 + 0.45 * np.sin(4.0 * x + 1.3) * np.sin(3.0 * z - 0.8) + 0.25 * np.sin(6.0 * (x + z) + 0.5)
    ground = ground * fields[..., None]
    # A soft edge of about one texel (at 32 px a texel spans ~0.05 rad) where sky meets hills.
    land = _smoothstep(-0.03, 0.03, ridge - y)[..., None]
    c = sky + (ground - sky) * land
    cos_sun = d @ SUN
    glow = 0.35 * np.exp(-(1.0 - cos_sun) / 0.02) + 0.6 * np.exp(-(1.0 - cos_sun) / 0.002)
    c = c + glow[..., None] * np.array([1.0, 0.85, 0.55])
    for k, phase, amp in RIPPLES:
        c = c + np.sin(d @ np.array(k) + phase)[..., None] * np.array(amp)
    return np.clip(c, 0.0, 1.0)


def skybox_faces(size=SKY_SIZE):
    """The six faces as uint8 ``(6, size, size, 3)`` in face order +X -X +Y -Y +Z -Z."""
    f, r, c = np.meshgrid(np.arange(6), np.arange(size), np.arange(size), indexing="ij")
    d = face_st_to_direction(f, (c + 0.5) / size, (r + 0.5) / size)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.round(255.0 * sky_colour(d)).astype(np.uint8)


# Profile of the body of revolution from the bottom pole to the top pole: (radius, height).
# Heights never decrease, so every horizontal slice is one closed curve around the z axis.
PROFILE = np.array(
    [
        (0.0, 0.0),  # bottom pole
        (3.4, 0.0),  # flat foot
        (4.6, 0.4),
        (5.4, 1.5),
        (5.7, 2.8),  # widest belly
        (5.3, 4.2),
        (4.2, 5.3),
        (2.7, 5.9),  # neck: a groove between the shoulder and the lid rim
        (3.3, 6.2),  # lid rim
        (2.5, 6.9),
        (0.45, 7.35),  # knob waist (a second groove)
        (1.2, 7.9),  # knob
        (0.7, 8.4),
        (0.0, 8.55),  # top pole
    ]
)
RING_STEP = 0.9  # the profile's segments are split into pieces of about this length (one ring each)
N_AZIMUTH = 20


def _rings():
    """``(radius, height)`` of every ring, poles included: the profile's corners plus points on its segments."""
    out = [PROFILE[0]]
    for a, b in zip(PROFILE[:-1], PROFILE[1:], strict=True):
        k = max(1, round(float(np.linalg.norm(b - a)) / RING_STEP))
        out.extend(a + (b - a) * i / k for i in range(1, k + 1))
    return np.array(out)


def _azimuths():
    """Azimuths in [0, 2 pi), denser near the spout (0) and the handle (pi) where the bulges are narrow."""
    u = np.arange(N_AZIMUTH) / N_AZIMUTH * 2.0 * np.pi
    return u - 0.35 * np.sin(2.0 * u)  # monotone (derivative 1 - 0.7 cos 2u > 0); fixed points 0, pi/2, pi


def _bulge(phi, z):
    """Extra radius (>= 0) at azimuth phi and height z: a spout rising to lid height at +X, a handle at -X."""
    dphi_spout = np.angle(np.exp(1j * phi))
    dphi_handle = np.angle(np.exp(1j * (phi - np.pi)))
    spout_z = _smoothstep(0.8, 2.6, z) * (1.0 - _smoothstep(6.2, 6.6, z)) * (0.3 + 0.7 * _smoothstep(1.5, 6.2, z))
    handle_z = _smoothstep(1.4, 2.4, z) * (1.0 - _smoothstep(4.8, 5.6, z))
    return 5.6 * spout_z * np.exp(-((dphi_spout / 0.16) ** 2)) + 3.0 * handle_z * np.exp(-((dphi_handle / 0.22) ** 2))


def teapot_like_mesh():
    """The closed teapot-like :class:`trimesh.Trimesh` (800 triangles, outward winding, +Z up)."""
    rings = _rings()
    phi = _azimuths()
    verts = [(0.0, 0.0, rings[0, 1])]
    for r, z in rings[1:-1]:
        rad = r + _bulge(phi, z)  # bulges vanish at z < 0.8 and z > 6.6, i.e. near both poles
        verts.extend(zip(rad * np.cos(phi), rad * np.sin(phi), np.full_like(phi, z), strict=True))
    verts.append((0.0, 0.0, rings[-1, 1]))
    verts = np.array(verts)
    n, m = N_AZIMUTH, len(rings) - 2
    top = len(verts) - 1
    faces = []
    for j in range(n):
        k = (j + 1) % n
        faces.append((0, 1 + k, 1 + j))  # bottom cap, facing -z
        for i in range(m - 1):
            a, b = 1 + i * n + j, 1 + i * n + k
            c, d = a + n, b + n
            faces.extend([(a, b, d), (a, d, c)])
        faces.append((top, 1 + (m - 1) * n + j, 1 + (m - 1) * n + k))  # top cap, facing +z
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # The grooves, the notch between spout and lid and the gaps beside the bulges: 14 % of the hull is outside.
    assert mesh.volume < 0.9 * mesh.convex_hull.volume, "should be clearly non-convex"
    return mesh


def main():
    """Write skybox/*.png and teapot_like.ply next to this script (overwriting them)."""
    sky = HERE / "skybox"
    sky.mkdir(exist_ok=True)
    for name, face in zip(FACE_NAMES, skybox_faces(), strict=True):
        iio.imwrite(sky / f"{name}.png", face)
    (HERE / "teapot_like.ply").write_bytes(trimesh.exchange.ply.export_ply(teapot_like_mesh(), vertex_normal=False))


if __name__ == "__main__":
    main()
