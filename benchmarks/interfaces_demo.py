"""The same glass sphere with one refraction (the lecture's cheat) and with two (enter and leave).

    .venv/bin/python benchmarks/interfaces_demo.py [--out docs/interfaces.png] [--size 192] [--eta 0.667]

Left: ``interfaces=1`` looks the environment up along the ray refracted once at the front
surface, as if the sphere were an infinite block of glass. Right: ``interfaces=2`` follows the ray
through the sphere and refracts it again on the way out, so the ball lens shows the environment
behind it upside down and the rim shows a compressed ring of the surroundings. Both on
``diffenv.procedural_envmap(128)``; a thin grey gutter separates the halves.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import numpy as np

import diffenv
from diffenv.images import write_image
from diffenv_cli.harness.timing import timed

ROOT = Path(__file__).resolve().parents[1]


def render_pair(size: int, eta: float, spp: int = 4) -> tuple[np.ndarray, np.ndarray]:
    env = diffenv.procedural_envmap(128)
    cam = diffenv.Camera.look_at((1.2, 0.9, 3.6), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40, size, size, spp=spp)
    sphere = diffenv.Sphere((0.0, 0.0, 0.0), 1.0)
    render = eqx.filter_jit(diffenv.render)
    out = []
    for k in (1, 2):
        scene = diffenv.Scene(cam, sphere, env, model="glass", edges="seamless", interfaces=k)
        out.append(np.asarray(render(scene, {"eta": eta})))
    return out[0], out[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "docs" / "interfaces.png"), help="PNG to write (default docs/interfaces.png)")
    ap.add_argument("--size", type=int, default=192, help="each half is size x size pixels (default 192)")
    ap.add_argument("--eta", type=float, default=0.667, help="n_outside / n_inside (default 0.667, air to glass)")
    ap.add_argument("--spp", type=int, default=4, help="samples per pixel (default 4)")
    a = ap.parse_args(argv)
    (one, two), seconds = timed(render_pair, a.size, a.eta, a.spp)  # compilation included: one call each
    gutter = np.full((a.size, 4, 3), 0.5)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image(out, np.concatenate([one, gutter, two], axis=1), force=True)
    diff = float(np.abs(one - two).mean())
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB) in {seconds:.1f} s; mean |interfaces=1 - interfaces=2| = {diff:.3f}")


if __name__ == "__main__":
    main()
