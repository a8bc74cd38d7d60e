"""Sharded rendering (diffenv.parallel): many views sharded by view, one view sharded by rows.

The test process has one CPU device, so the multi-device checks run in a subprocess with two
emulated CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``); it prints its
measurements as JSON and the assertions happen here. The one-device tests run in process.

Tolerance: the sharded program runs the same operations as ``diffenv.render`` per view, but
batched by ``vmap`` and fused differently by XLA, so results may differ in the last bits (a
reordered sum, a contracted multiply-add), not bitwise. In float64 with O(1) texel values that
is ~1e-15; 1e-12 leaves a 1000x margin while any real error (a wrong view, a shifted row, a
padded view leaking in) is O(0.1).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest
from jax.sharding import AxisType

import diffenv
from diffenv.parallel import device_mesh, render_tiled, render_views

TOL = 1e-12
ROOT = Path(__file__).resolve().parents[1]
EYES = [(0.0, 0.5, 4.0), (1.5, 0.8, 3.5), (-2.0, 1.0, 3.2), (0.3, -1.5, 3.6)]

# Run with two emulated CPU devices. Three views on two devices exercise the padding (3 -> 4);
# four views share that compilation and show the output sharded by view. H = 21 rows on two
# devices exercise the row padding with the trilinear footprint (which looks at the next row);
# H = 20 (with a precomputed geometry pass) shows the output sharded by rows.
SCRIPT = r"""
import json
import equinox as eqx
import jax
import jax.numpy as jnp
import diffenv
from diffenv.parallel import render_tiled, render_views

EYES = __EYES__
env = diffenv.procedural_envmap(32, "studio")


def scene(eye, model="dispersion", h=20, **kw):
    cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 40, 24, h)
    return diffenv.Scene(cam, diffenv.Sphere(), env, model, edges="seamless", **kw)


def where(x):
    return dict(
        shape=list(x.shape),
        devices=sorted(d.id for d in x.sharding.device_set),
        shards=sorted([s.device.id, list(s.data.shape)] for s in x.addressable_shards),
        replicated=bool(x.sharding.is_fully_replicated),
    )


def diff(a, b):
    return float(jnp.max(jnp.abs(a - b)))


res = dict(devices=len(jax.devices()), x64=bool(jax.config.jax_enable_x64))
ref = eqx.filter_jit(diffenv.render)
p = diffenv.Dispersion()
scenes = [scene(e) for e in EYES]
refs = jnp.stack([ref(s, p) for s in scenes])
out3 = render_views(scenes[:3], p)
out4 = render_views(scenes, p)
res["views3"] = dict(where(out3), diff=diff(out3, refs[:3]))
res["views4"] = dict(where(out4), diff=diff(out4, refs))

# Reverse mode through the sharded path (device_put and sharding constraints transpose).
# Jitted, so each side compiles once (the per-view grad takes the scene as an argument).
glass = [scene(e, "glass") for e in EYES[:3]]
eta = jnp.asarray(0.67)
g = jax.jit(jax.grad(lambda eta: jnp.sum(render_views(glass, diffenv.Glass(eta)))))(eta)
view_grad = eqx.filter_jit(jax.grad(lambda eta, s: jnp.sum(diffenv.render(s, diffenv.Glass(eta)))))
g_ref = sum(view_grad(eta, s) for s in glass)
res["grad"] = dict(grad=float(g), ref=float(g_ref))

# Rows: 21 on 2 devices pads one row; trilinear with the footprint LOD looks at the next row.
s = scene(EYES[1], "mirror", h=21, filter="trilinear")
out = render_tiled(s)
res["tiled21"] = dict(where(out), diff=diff(out, ref(s, None)))
# 20 rows split evenly; a precomputed pass (reuses the per-view reference render above).
out = render_tiled(scenes[1], p, diffenv.geometry_pass(scenes[1]))
res["tiled20_pass"] = dict(where(out), diff=diff(out, refs[1]))
print("RESULT " + json.dumps(res))
"""


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """Run SCRIPT on two emulated CPU devices; its measurements as a dict."""
    path = tmp_path_factory.mktemp("parallel") / "sharded.py"
    path.write_text(SCRIPT.replace("__EYES__", repr(EYES)))
    env = dict(os.environ)
    env.update(
        XLA_FLAGS=(env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip(),
        JAX_ENABLE_X64="1",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p]),
    )
    proc = subprocess.run([sys.executable, str(path)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"subprocess failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    res = json.loads(lines[-1][len("RESULT ") :])
    assert res["devices"] == 2 and res["x64"], res
    return res


def _check_close(name, measured):
    assert measured <= TOL, f"{name}: max |sharded - per-view render| = {measured:.3g} > {TOL:.0e} (excess {measured / TOL:.3g}x)"


def test_views_padded_3_on_2_devices_equal_per_view_renders(two_devices):
    r = two_devices["views3"]
    print(f"3 views on 2 devices: max abs diff {r['diff']:.3g}")
    _check_close("3 views", r["diff"])
    assert r["shape"] == [3, 20, 24, 3]
    # 3 views cannot be split evenly over 2 devices: after the padded view is dropped the result
    # lives replicated on both devices (documented in render_views).
    assert r["devices"] == [0, 1] and r["replicated"]


def test_views_4_on_2_devices_are_sharded_by_view(two_devices):
    r = two_devices["views4"]
    print(f"4 views on 2 devices: max abs diff {r['diff']:.3g}")
    _check_close("4 views", r["diff"])
    assert not r["replicated"]
    assert r["shards"] == [[0, [2, 20, 24, 3]], [1, [2, 20, 24, 3]]]


def test_views_grad_on_2_devices_equals_sum_of_per_view_grads(two_devices):
    r = two_devices["grad"]
    err = abs(r["grad"] - r["ref"])
    assert err <= 1e-10 * max(1.0, abs(r["ref"])), f"d sum / d eta: sharded {r['grad']!r}, per-view {r['ref']!r}, diff {err:.3g}"


def test_tiled_21_rows_on_2_devices_equal_render(two_devices):
    r = two_devices["tiled21"]
    print(f"21 rows on 2 devices (trilinear footprint): max abs diff {r['diff']:.3g}")
    _check_close("tiled, 21 rows", r["diff"])
    # 21 rows cannot be split evenly: after the crop the image is replicated on both devices.
    assert r["shape"] == [21, 24, 3] and r["devices"] == [0, 1] and r["replicated"]


def test_tiled_20_rows_on_2_devices_are_sharded_by_row(two_devices):
    r = two_devices["tiled20_pass"]
    print(f"20 rows on 2 devices (dispersion, precomputed pass): max abs diff {r['diff']:.3g}")
    _check_close("tiled, 20 rows", r["diff"])
    assert not r["replicated"]
    assert r["shards"] == [[0, [10, 24, 3]], [1, [10, 24, 3]]]


# -- one device, in process ---------------------------------------------------------------------
# One model and image size throughout (glass, 12x10), so the per-view reference compiles once.

_render = eqx.filter_jit(diffenv.render)


@pytest.fixture(scope="module")
def env():
    return diffenv.procedural_envmap(16, "studio")


def _scene(env, eye, model="glass", w=12, h=10):
    cam = diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 40, w, h)
    return diffenv.Scene(cam, diffenv.Sphere(), env, model, edges="seamless")


def test_device_mesh_is_one_auto_axis():
    mesh = device_mesh(axis="rows")
    assert mesh.axis_names == ("rows",) and mesh.size == len(jax.devices())
    assert mesh.axis_types == (AxisType.Auto,)


def test_render_views_one_device_equals_per_view_renders(env):
    scenes = [_scene(env, e) for e in EYES[:3]]
    p = diffenv.Glass(0.67)
    ref = jnp.stack([_render(s, p) for s in scenes])
    out = render_views(scenes, p)
    assert out.shape == (3, 10, 12, 3)
    _check_close("3 views, 1 device", float(jnp.max(jnp.abs(out - ref))))
    # A single view: every leaf is shared, vmap runs over a size-1 axis.
    _check_close("1 view", float(jnp.max(jnp.abs(render_views(scenes[:1], p)[0] - ref[0]))))


def test_render_views_grad_equals_sum_of_per_view_grads(env):
    # Jitted grads: one compilation each (the per-view one takes the scene as an argument).
    scenes = [_scene(env, e) for e in EYES[:3]]
    views_grad = eqx.filter_jit(jax.grad(lambda eta, ss: jnp.sum(render_views(ss, diffenv.Glass(eta)))))
    view_grad = eqx.filter_jit(jax.grad(lambda eta, s: jnp.sum(diffenv.render(s, diffenv.Glass(eta)))))
    eta = jnp.asarray(0.67)
    g = float(views_grad(eta, scenes))
    ref = sum(float(view_grad(eta, s)) for s in scenes)
    assert abs(g - ref) <= 1e-10 * abs(ref), f"d sum / d eta: render_views {g!r}, sum of per-view {ref!r}, diff {abs(g - ref):.3g}"


def test_render_tiled_one_device_equals_render(env):
    s = _scene(env, EYES[1])
    p = diffenv.Glass(0.67)
    _check_close("tiled, 1 device", float(jnp.max(jnp.abs(render_tiled(s, p) - _render(s, p)))))


def test_render_views_mismatched_camera_size_names_the_view(env):
    scenes = [_scene(env, e) for e in EYES[:3]]
    scenes[2] = _scene(env, EYES[2], w=16)
    with pytest.raises(diffenv.InputError, match=r"view 2 differs from view 0: static field scene\.camera\.width is 16, not 12"):
        render_views(scenes)


def test_render_views_mismatched_geometry_and_passes_are_named(env):
    a, b = _scene(env, EYES[0]), _scene(env, EYES[1])
    torus = diffenv.Scene(b.camera, diffenv.Torus(), env, "glass", edges="seamless")
    with pytest.raises(diffenv.InputError, match=r"view 1 differs from view 0: scene\.geometry is a Torus, not a Sphere"):
        render_views([a, torus])
    with pytest.raises(diffenv.InputError, match=r"view 1 differs from view 0: static field scene\.model"):
        render_views([a, _scene(env, EYES[1], "mirror")])
    # Passes are checked before anything runs: their shapes (eval_shape) are enough here.
    pa, small = jax.eval_shape(diffenv.geometry_pass, a), jax.eval_shape(diffenv.geometry_pass, _scene(env, EYES[1], w=8))
    with pytest.raises(diffenv.InputError, match="one pass per scene"):
        render_views([a, b], None, [pa])
    with pytest.raises(diffenv.InputError, match=r"passes\[1\]: expected \(spp, H, W\) = \(1, 10, 12\)"):
        render_views([a, b], None, [pa, small])
    with pytest.raises(diffenv.InputError, match="at least one scene"):
        render_views([])
