"""Regenerate the synthetic datasets with known truth (deterministic).

Run from the repository root:  python data/synthetic/make_datasets.py [--force]

Each dataset folder holds ``scene.json`` (cameras with their target ``image``; no material
parameters), the target images, and ``truth.json`` (the parameters that rendered them, the noise
and quantisation applied). Targets are rendered in float64 and stored as float32 ``.npy``
(noise-free) or 8-bit PNG (noisy / quantised). The environment is the shipped procedural one,
so no external data is needed.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import diffenv  # noqa: E402
from diffenv.images import write_image  # noqa: E402

HERE = Path(__file__).resolve().parent
ENV = {"procedural": "studio", "size": 64}


def _cam(eye, size=64, fov=38):
    return {"eye": list(map(float, eye)), "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": fov, "width": size, "height": size}


def _write(name, scene, truth_params, *, noise=0.0, quantise=False, seed=0, extra_files=None, note=""):
    folder = HERE / name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for fname, data in (extra_files or {}).items():
        (folder / fname).write_bytes(data)
    ext = "png" if quantise else "npy"
    for i, cam in enumerate(scene["cameras"]):
        cam["image"] = f"view{i}.{ext}"
    (folder / "scene.json").write_text(json.dumps(scene, indent=2) + "\n")
    sf = diffenv.load_scene(folder / "scene.json")
    params = diffenv.make_params(sf.model, truth_params)
    rng = np.random.default_rng(seed)
    render = eqx.filter_jit(diffenv.render)
    for i, sc in enumerate(sf.scenes):
        img = np.asarray(render(sc, params), dtype=np.float64)
        if noise:
            img = img + rng.normal(0.0, noise, img.shape)
        if quantise:
            write_image(folder / f"view{i}.png", img, force=True)
        else:
            np.save(folder / f"view{i}.npy", img.astype(np.float32))
    truth = {"model": sf.model, "params": truth_params, "noise_sigma": noise, "quantised_8bit": quantise, "seed": seed, "note": note}
    (folder / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    print(f"wrote {folder.relative_to(HERE.parents[1])} ({len(sf.scenes)} view(s))")


def _teapot_like() -> bytes:
    """A closed, teapot-like body of revolution (pot and lid knob), made with trimesh."""
    prof = np.array(
        [[0.0, -0.55], [0.55, -0.55], [0.8, -0.3], [0.85, 0.0], [0.75, 0.3], [0.45, 0.45], [0.15, 0.5], [0.12, 0.62], [0.0, 0.66]]
    )
    body = trimesh.creation.revolve(prof, sections=48)
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # revolve axis z -> y
    body.merge_vertices()
    assert body.is_watertight, "profile must give a closed mesh"
    return body.export(file_type="obj").encode()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.parse_args()
    sphere = {"type": "sphere", "center": [0, 0, 0], "radius": 1.0}
    disp = {"eta": [0.66, 0.67, 0.68], "bias": 0.1, "scale": 0.9, "power": 2.0}
    two_views = [_cam([0, 0.5, 4.0]), _cam([2.8, 0.8, 2.8])]
    base = {"model": "dispersion", "geometry": sphere, "envmap": ENV, "render": {"filter": "bilinear", "edges": "seamless"}}
    _write("sphere_dispersion", {**base, "cameras": [dict(c) for c in two_views]}, disp, note="noise-free float32")
    _write(
        "sphere_dispersion_noisy",
        {**base, "cameras": [dict(c) for c in two_views]},
        disp,
        noise=0.01,
        quantise=True,
        seed=1,
        note="Gaussian noise sigma 0.01, then 8-bit PNG",
    )
    torus = {"type": "torus", "center": [0, 0, 0], "axis": [0, 1, 0.4], "major": 1.0, "minor": 0.4}
    _write(
        "torus_fresnel",
        {"model": "fresnel", "geometry": torus, "envmap": ENV, "render": {"edges": "seamless"}, "cameras": [_cam([0, 1.2, 3.6])]},
        {"eta": 0.7, "bias": 0.05, "scale": 1.2, "power": 3.0},
        note="noise-free float32",
    )
    _write(
        "sphere_glossy",
        {
            "model": "glossy",
            "geometry": sphere,
            "envmap": ENV,
            "lights": [{"type": "directional", "direction": [1, 1, 1], "color": [1, 1, 1]}],
            "cameras": [_cam([0, 0.5, 4.0])],
        },
        {"w": 0.4, "ambient": [0.05, 0.05, 0.05], "diffuse": [0.6, 0.3, 0.2], "specular": [0.4, 0.4, 0.4], "shininess": 24.0},
        note="noise-free float32",
    )
    _write(
        "sphere_mirror",
        {"model": "mirror", "geometry": sphere, "envmap": ENV, "cameras": [_cam([0, 0.5, 4.0])]},
        {},
        quantise=True,
        note="a mirror: nothing to fit",
    )
    _write(
        "teapot_glass",
        {
            "model": "fresnel",
            "geometry": {"type": "mesh", "path": "teapot_like.obj", "smooth": True},
            "envmap": ENV,
            "render": {"edges": "seamless"},
            "cameras": [_cam([0.0, 0.8, 3.4])],
        },
        {"eta": 0.68, "bias": 0.08, "scale": 1.0, "power": 2.5},
        extra_files={"teapot_like.obj": _teapot_like()},
        note="trimesh-generated closed body of revolution",
    )


if __name__ == "__main__":
    main()
