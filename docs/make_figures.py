"""Regenerate docs/models.png: one render of each shading model on the shipped environment.

Run from the repository root:  python docs/make_figures.py
"""

from pathlib import Path

import equinox as eqx
import numpy as np

import diffenv
from diffenv.images import write_image

OUT = Path(__file__).resolve().parent / "models.png"


def main():
    env = diffenv.procedural_envmap(128, "studio")
    cam = diffenv.Camera.look_at((1.2, 0.9, 3.6), (0, 0, 0), (0, 1, 0), 40, 160, 160, spp=4)
    sphere = diffenv.Sphere((0, 0, 0), 1.0)
    light = diffenv.Light((1.0, 1.0, 0.6))
    models = [
        ("skybox", None),
        ("mirror", None),
        ("glossy", diffenv.Glossy(w=0.35, diffuse=(0.7, 0.25, 0.2), specular=0.5, shininess=40.0)),
        ("glass", diffenv.Glass(0.67)),
        ("fresnel", diffenv.Fresnel(0.67, 0.05, 1.0, 2.5)),
        ("dispersion", diffenv.Dispersion((0.62, 0.67, 0.72), 0.05, 1.0, 2.5)),
    ]
    render = eqx.filter_jit(diffenv.render)
    tiles = []
    for model, params in models:
        scene = diffenv.Scene(cam, None if model == "skybox" else sphere, env, model, edges="seamless", lights=(light,))
        tiles.append(np.asarray(render(scene, params)))
    write_image(OUT, np.concatenate(tiles, axis=1), force=True)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
