"""``"targets": {"encoding": "srgb"}``: 8-bit photographs are decoded to linear before fitting."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np

from diffenv_cli.fit import load_folder

SCENE = {
    "model": "glass",
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "envmap": {"procedural": "studio", "size": 8},
    "cameras": [{"eye": [0, 0, 4], "target": [0, 0, 0], "width": 4, "height": 3, "image": "view0.png"}],
}


def _srgb_to_linear(c):
    """The sRGB transfer function's inverse (IEC 61966-2-1), written out here."""
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_srgb_targets_are_decoded_and_linear_ones_are_not(tmp_path):
    codes = np.arange(36, dtype=np.uint8).reshape(3, 4, 3) * 7  # 0 ... 245
    iio.imwrite(tmp_path / "view0.png", codes)
    for encoding, expected in (("srgb", _srgb_to_linear(codes / 255.0)), ("linear", codes / 255.0), (None, codes / 255.0)):
        scene = dict(SCENE, targets={"encoding": encoding}) if encoding else SCENE
        (tmp_path / "scene.json").write_text(json.dumps(scene))
        ff = load_folder(tmp_path)
        assert ff.scene_file.target_encoding == (encoding or "linear")
        np.testing.assert_allclose(ff.targets[0], expected, rtol=1e-12, atol=1e-15)
    # A mid grey code 128 is 0.2158605 in linear light (the published value of the curve).
    np.testing.assert_allclose(_srgb_to_linear(np.array(128 / 255.0)), 0.2158605, atol=1e-7)


def test_photo_fits_sample_each_pixel_unless_the_file_says(tmp_path):
    """sRGB targets are photographs: cameras without ``spp`` get PHOTO_SPP; a given spp, and
    linear targets, keep the file's (1 by default)."""
    from diffenv_cli.fit_folder import PHOTO_SPP

    iio.imwrite(tmp_path / "view0.png", np.zeros((3, 4, 3), np.uint8))
    iio.imwrite(tmp_path / "view1.png", np.zeros((3, 4, 3), np.uint8))
    cams = [SCENE["cameras"][0], dict(SCENE["cameras"][0], image="view1.png", spp=2)]
    for encoding, expected in (("srgb", [PHOTO_SPP, 2]), ("linear", [1, 2])):
        (tmp_path / "scene.json").write_text(json.dumps(dict(SCENE, cameras=cams, targets={"encoding": encoding})))
        ff = load_folder(tmp_path)
        assert [s.camera.spp for s in ff.scene_file.scenes] == expected, encoding
    assert PHOTO_SPP > 1
