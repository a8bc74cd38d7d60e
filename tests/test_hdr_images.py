"""Float image files: ``.exr`` and ``.hdr`` read linear (targets and equirect environment maps).

The files are written here by independent means: an uncompressed Radiance RGBE file assembled
byte by byte from its published format (mantissa * 2^(exponent - 136), Greg Ward's
"Real Pixels"), and an EXR written through the OpenEXR bindings' own API; diffenv must read the
values they encode, unclipped (above 1) and without any sRGB decoding.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffenv
from diffenv.images import read_image, write_image

pytest.importorskip("cv2", reason="the hdr extra (opencv-python-headless) is not installed")
OpenEXR = pytest.importorskip("OpenEXR", reason="the hdr extra (OpenEXR) is not installed")


def rgbe_file(path, img):
    """Write ``img`` ``(H, W, 3)`` as a flat (not run-length encoded) Radiance file; return the values it encodes."""
    H, W, _ = img.shape
    m = img.max(axis=-1)
    e = np.floor(np.log2(m)) + 1  # m / 2^e in [0.5, 1)
    mant = np.floor(img / 2.0 ** e[..., None] * 256).astype(np.uint8)
    data = np.concatenate([mant, (e + 128).astype(np.uint8)[..., None]], axis=-1)
    path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y %d +X %d\n" % (H, W) + data.tobytes())
    step = 2.0 ** (e[..., None] - 8)  # one mantissa step of the pixel's shared exponent
    return (mant + 0.5) * step, step


def test_radiance_hdr_reads_linear_values_above_one(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.uniform(0.05, 6.0, (5, 7, 3))
    encoded, step = rgbe_file(tmp_path / "x.hdr", img)
    back = read_image(tmp_path / "x.hdr", linear=True)  # linear=True must not decode a float file
    assert back.shape == (5, 7, 3) and back.max() > 1.0
    # Decoders differ in the half-step offset (m or m + 0.5): within half a mantissa step of the
    # encoded value, and within one step of the original.
    assert np.all(np.abs(back - encoded) <= 0.5 * step * (1 + 1e-6))
    assert np.all(np.abs(back - img) <= step)


def test_exr_reads_exact_float32(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.uniform(0.0, 20.0, (4, 6, 3)).astype(np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"R": img[..., 0].copy(), "G": img[..., 1].copy(), "B": img[..., 2].copy()}) as f:
        f.write(str(tmp_path / "x.exr"))
    np.testing.assert_array_equal(read_image(tmp_path / "x.exr"), img.astype(np.float64))


@pytest.mark.parametrize("suffix", [".exr", ".hdr", ".pfm"])
def test_write_image_float_round_trip(tmp_path, suffix):
    img = np.linspace(0.01, 5.0, 4 * 5 * 3).reshape(4, 5, 3)
    write_image(tmp_path / f"x{suffix}", img)
    back = read_image(tmp_path / f"x{suffix}")
    if suffix == ".hdr":  # RGBE: 8-bit mantissas under the pixel's largest channel's exponent
        assert np.all(np.abs(back - img) <= 2.0**-7 * img.max(axis=-1, keepdims=True))
    else:  # float32
        np.testing.assert_allclose(back, img, rtol=1e-7)


@pytest.mark.parametrize("suffix", [".exr", ".hdr"])
def test_hdr_equirect_environment_loads_linear(tmp_path, suffix):
    """A constant lat-long environment of radiance 2.5 gives a cube map of 2.5 everywhere (not clipped
    to 1, not sRGB-decoded), from the API and from a scene file."""
    H = 16
    img = np.full((H, 2 * H, 3), 2.5) * np.array([1.0, 0.8, 0.4])
    write_image(tmp_path / f"env{suffix}", img)
    rtol = 2.0**-7 if suffix == ".hdr" else 1e-7
    cube = diffenv.CubeMap.from_equirect(tmp_path / f"env{suffix}", 8)
    np.testing.assert_allclose(np.asarray(cube.faces), np.broadcast_to(img[0, 0], np.shape(cube.faces)), rtol=rtol)
    scene = {
        "model": "skybox",
        "camera": {"eye": [0, 0, 0], "target": [0, 0, -1], "width": 4, "height": 4},
        "envmap": {"equirect": f"env{suffix}", "size": 8},
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    sf = diffenv.load_scene(tmp_path / "scene.json")
    out = np.asarray(diffenv.render(sf.scene))
    np.testing.assert_allclose(out, np.broadcast_to(img[0, 0], out.shape), rtol=rtol)
