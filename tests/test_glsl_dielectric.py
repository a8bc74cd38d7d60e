"""GLSL parity for the dielectric model: its exported programs, the viewer's chain, and headless-Chromium snapshots.

The compile checks need glslangValidator (``apt-get install glslang-tools``), the parity tests
Chromium (``apt-get install chromium``); each skips cleanly without its tool. The parity tests
render in WebGL2 (SwiftShader) at 64x64 over a 32^2 procedural cube map quantised to 8 bits as
the page uploads it, and compare with ``diffenv.render(edges="seamless", filter="bilinear")``: the
99th percentile of the per-pixel error (max over RGB) over the hit mask eroded by 2 pixels must be
within 1/255, as tests/test_glsl.py requires of the other models.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import equinox as eqx
import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_erosion

import diffenv
from diffenv.glsl import (
    VERSIONS,
    compile_check_html,
    export_glsl,
    fragment_program,
    raycast_program,
    vertex_program,
    viewer_html,
    viewer_params,
)
from diffenv.materials import Dielectric
from diffenv_cli import browser

S = 64
TOL = 1.0  # in 1/255 units
render = eqx.filter_jit(diffenv.render)
geometry_pass = eqx.filter_jit(diffenv.geometry_pass)


def env8(size=32, kind="studio"):
    """A procedural cube map quantised to 8 bits exactly as the viewer uploads it."""
    faces = np.asarray(diffenv.procedural_envmap(size, kind).faces, np.float64)
    return diffenv.CubeMap.from_faces(np.round(np.clip(faces, 0, 1) * 255) / 255)


ENV = env8()
TORUS = diffenv.Torus((0, 0, 0), (0.2, 1, 0.1), 0.9, 0.35)


def scene_for(geometry=None, eye=(0.3, 0.6, 3.2), **kw):
    geometry = diffenv.Sphere((0.05, -0.02, 0.0), 1.0) if geometry is None else geometry
    cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 40, S, S)
    return diffenv.Scene(cam, geometry, ENV, "dielectric", edges="seamless", filter="bilinear", **kw)


def p99_error(img_u8, scene, params):
    """99th percentile over the eroded hit mask of |snapshot - render| in 1/255 (max over RGB)."""
    ref = np.clip(np.asarray(render(scene, params), np.float64), 0, 1)
    err = np.abs(np.asarray(img_u8, np.float64) / 255.0 - ref).max(axis=-1) * 255.0
    hit = binary_erosion(np.asarray(geometry_pass(scene).hits.mask[0]), iterations=2)
    assert hit.sum() > 100, "too few pixels to compare"
    return float(np.percentile(err[hit], 99))


# -- export (no tools) ---------------------------------------------------------------------------
def test_export_writes_the_dielectric_program_with_its_values():
    files = export_glsl(scene_for(interfaces=2), Dielectric(0.6543), envmap=False)
    for ver in VERSIONS:
        src = files[f"{ver}/dielectric.frag"]
        assert src.count("{") == src.count("}") and "fresnel_dielectric(" in src and "void main()" in src
    assert re.search(r"const float eta_ratio = 0\.6543;", files["glsl300es/dielectric.frag"])
    assert "uniform float eta_ratio = 0.6543;" in files["glsl330/dielectric.frag"]
    rc = files["glsl330/raycast.frag"]
    assert "uniform int model = 6;" in rc and "uniform int interfaces = 2;" in rc and "dielectric_chain(" in rc
    rgb = fragment_program("dielectric", Dielectric((0.61, 0.65, 0.69)), version="glsl330")
    assert "uniform vec3 eta_ratio = vec3(0.61, 0.65, 0.69);" in rgb and "eta.b, reflection).b" in rgb
    assert "dielectric" in files["README.md"] and '"dielectric"' in files["params.json"]


def test_viewer_params_and_checks():
    pbm = viewer_params("dispersion", diffenv.Dispersion((0.6, 0.66, 0.72)))
    assert np.allclose(pbm["dielectric"].eta, (0.6, 0.66, 0.72))  # the dielectric keeps an RGB eta
    pbm = viewer_params("dielectric", Dielectric(0.7))
    assert float(pbm["glass"].eta) == pytest.approx(0.7) and np.allclose(pbm["dispersion"].eta, 0.7)
    mesh = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(1, 1.0), backend="jax")
    with pytest.raises(diffenv.InputError, match="one interface"):
        viewer_html(scene_for(mesh, interfaces=2), None)
    page = viewer_html(scene_for(), Dielectric(0.7))
    assert '"dielectric"' in page and "m === 'dielectric'" in page


# -- glslangValidator ------------------------------------------------------------------------------
def test_glslang_validates_the_dielectric_programs(tmp_path):
    exe = shutil.which("glslangValidator")
    if exe is None:
        pytest.skip("glslangValidator not installed (apt-get install glslang-tools)")
    progs = {}
    for geo, eta in ((None, 0.7), (TORUS, (0.6, 0.65, 0.7))):
        files = export_glsl(scene_for(geo, interfaces=2), Dielectric(eta), envmap=False)
        progs.update({f"{type(geo).__name__}_{k}": v for k, v in files.items() if k.endswith((".frag", ".vert"))})
    for ver in VERSIONS:
        progs[f"rgb_{ver}_dielectric.frag"] = fragment_program("dielectric", Dielectric((0.6, 0.65, 0.7)), version=ver)
    for k, src in progs.items():
        for define in ("", "#define DIFFENV_UNIFORMS\n"):
            f = tmp_path / k.replace("/", "_")
            f.write_text(src.replace("\n", "\n" + define, 1))
            r = subprocess.run([exe, str(f)], capture_output=True, text=True)
            assert r.returncode == 0, f"{k} {define!r}: {r.stdout[-800:]}"


# -- Chromium ------------------------------------------------------------------------------------
def test_webgl2_compiles_the_dielectric_programs(chromium):
    files = export_glsl(scene_for(interfaces=2), Dielectric(0.7), envmap=False)
    progs = {
        "dielectric": (vertex_program(), files["glsl300es/dielectric.frag"]),
        "dielectric_rgb": (vertex_program(), fragment_program("dielectric", Dielectric((0.6, 0.65, 0.7)))),
        "raycast": (files["glsl300es/raycast.vert"], files["glsl300es/raycast.frag"]),
        "raycast_torus": raycast_program(scene_for(TORUS, interfaces=2), Dielectric(0.7)),
    }
    for k in list(progs):
        v, f = progs[k]
        progs[k + "+uniforms"] = (v, f.replace("#version 300 es\n", "#version 300 es\n#define DIFFENV_UNIFORMS\n", 1))
    res = browser.run_page(compile_check_html(progs))["programs"]
    assert not {k: v["log"] for k, v in res.items() if not v["ok"]}


PARITY = [
    pytest.param(dict(interfaces=1), 0.66, id="1-interface"),
    pytest.param(dict(interfaces=2), 0.66, id="2-interfaces"),
    pytest.param(dict(interfaces=2, tir="black", max_bounces=1), (0.62, 0.66, 0.70), id="rgb-tir-black"),
    pytest.param(dict(interfaces=2), 1.25, id="less-dense-entry-tir"),
    pytest.param(dict(interfaces=2, eye=(0.1, 0.2, 0.3)), 0.66, id="camera-inside"),
    pytest.param(dict(geometry="mesh"), 0.66, id="mesh-1-interface"),
    # slow: JAX takes ~30 s to compile the torus chain (Chromium ~2 s)
    pytest.param(dict(interfaces=2, geometry="torus", max_bounces=2), 0.66, id="torus-2-interfaces", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("kw, eta", PARITY)
def test_parity_with_render(chromium, kw, eta):
    kw = dict(kw)
    geo = {"torus": TORUS, "mesh": diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(3, 1.0)), None: None}[kw.pop("geometry", None)]
    sc = scene_for(geo, **kw)
    params = Dielectric(np.asarray(eta, float))
    img = browser.snapshot_images(viewer_html(sc, params, snapshot=True))["dielectric"]
    assert img.shape == (S, S, 3) and img.dtype == np.uint8
    err = p99_error(img, sc, params)
    print(f"{kw} eta={eta}: p99 {err:.3f}/255 on the object")
    assert err <= TOL
