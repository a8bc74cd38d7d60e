"""Numerical stability sweep: NaN/Inf counts and AD-vs-FD error over random and extreme configurations.

    python benchmarks/stability.py [--n 1000000] [--small] [--fd-samples 64] [--image 8] [--seed 0]

Three stages, each in float32 and float64:

* ``optics``: one configuration is one (I, N, eta, bias, scale, power) tuple through reflect,
  refract and fresnel_weight.
* ``sampling``: one configuration is one (direction, lod) lookup, per filter and edge mode,
  differentiated in the direction, the lod and the texels.
* ``render``: one configuration is one shaded pixel: ``n // image**2`` random parameter sets
  (material parameters, sphere centre and radius, camera position, scene scale 1e-3 .. 1e3),
  each rendering an ``image x image`` view of a sphere (vmapped), differentiated in the material
  parameters and the sphere centre and radius. A ``-2`` suffix on a model (``dielectric-2``,
  ``fresnel-2``) renders it with ``interfaces=2`` (the dielectric's chain of internal
  reflections; the Fresnel model's exit trace), ``max_bounces`` 4.
* ``kernel``: the fused CPU kernel (:mod:`diffenv.kernel`) on its own, with the derivatives the
  fits take from it: one configuration is one ray, ``n // 1024`` parameter sets of 1024 rays each
  (random incidence with the optics stage's extremes, a third arriving from inside, a tenth
  missing, zero directions), bilinear lookups, differentiated in the material parameters only
  (the kernel's own Jacobian). The rays and normals of the render stage carry tangents, so its
  JVPs are the reference's; its values are the kernel's on the CPU. With ``fresnel-2`` and
  ``dielectric-2`` among the models, the kernel's two-interface rows trace the same rays from
  hit points on a sphere (dispersion with a Fresnel exit; the dielectric's chain), ``max_bounces`` 4;
  their JVP count includes the pose's tangents (:func:`diffenv.kernel.pose_tangents`, a fit's
  free pose) along random tangents of the normals, hit points and sphere.

About 15% of each stage's configurations are extremes: normal and grazing incidence, TIR just
below, at and above onset, eta 1, 1e-3 and 10, power 1e-4 and 200, saturated Fresnel clamps,
cube edges, corners and points within 1e-7 of them, zero and tiny directions, near-tangent
spheres, scene scales 1e-3 and 1e3. Every configuration gets a value, a JVP (random tangent) and
a VJP (random cotangent); the NaN/Inf entries of each are counted. A float64 subsample of
``--fd-samples`` configurations is compared with central finite differences (step 1e-6) along
the JVP tangent; entries whose one-sided differences disagree (a kink or a jump within one step:
texel centres, seams, silhouettes, TIR onset, the clamp) are excluded and counted, and the
largest relative error over the rest is reported, ``max |AD - FD| / max(|FD|_max, 1e-6)`` per
configuration. Prints one markdown table (rows per stage, model or mode, dtype).
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import diffenv as de  # noqa: E402
from diffenv import kernel  # noqa: E402
from diffenv.geometry import Hits  # noqa: E402
from diffenv.materials import Dielectric  # noqa: E402
from diffenv.sampling import prepare  # noqa: E402
from diffenv_cli.harness.tables import markdown_table  # noqa: E402

MODELS = ("glass", "fresnel", "dispersion", "mirror", "glossy", "dielectric", "dielectric-2", "fresnel-2")
DTYPES = ("float32", "float64")
STAGES = ("optics", "sampling", "render", "kernel")
KERNEL_MODELS = ("glass", "fresnel", "dispersion", "dielectric")
# The kernel's two-interface rows, run with the render model they trace.
KERNEL_TWO = {"fresnel-2": "dispersion 2 interfaces", "dielectric-2": "dielectric 2 interfaces"}
# The kernel's two-interface rows trace through this sphere (centre, radius) with a Fresnel exit.
KERNEL_SPHERE = (0.1, -0.2, 0.05, 1.3)
KERNEL_RAYS = 1024  # rays per parameter set
SAMPLING_MODES = tuple((f, e) for f in ("nearest", "bilinear", "trilinear") for e in ("clamp", "seamless"))
FD_EPS = 1e-6
KINK = 1e-4  # one-sided FDs differing by more than KINK*(1 + |FD|): a kink within one step
CHUNK = 1 << 15  # configurations (optics, sampling) or pixels (render) per compiled call


def _dt(name):
    return {"float32": jnp.float32, "float64": jnp.float64}[name]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _nonfinite(tree):
    return sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact))


def _nonfinite_rows(x):
    """Non-finite entries per configuration (leading axis)."""
    return jnp.sum(~jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)


def _fd_errors(jv, fd, fwd, bwd):
    """Per configuration (leading axis): max relative error at smooth entries, and excluded entries."""
    jv, fd, fwd, bwd = (np.asarray(x, np.float64).reshape(len(x), -1) for x in (jv, fd, fwd, bwd))
    smooth = np.abs(fwd - bwd) <= KINK * (1 + np.abs(fd))
    scale = np.maximum(np.max(np.abs(fd), axis=1), 1e-6)
    err = np.where(smooth, np.abs(jv - fd), 0.0).max(axis=1) / scale
    return err, int((~smooth).sum()), int(smooth.size)


def _row(stage, name, dtype, configs, sets, nf, fd=None):
    err, excluded, entries, checked = fd if fd is not None else (None, 0, 0, 0)
    return dict(
        stage=stage,
        name=name,
        dtype=dtype,
        configs=int(configs),
        sets=int(sets),
        nonfinite_value=int(nf[0]),
        nonfinite_jvp=int(nf[1]),
        nonfinite_vjp=int(nf[2]),
        nonfinite=int(sum(nf)),
        fd_checked=int(checked),
        fd_excluded=excluded,
        fd_entries=entries,
        fd_max_rel_err=err,
    )


# -- optics --------------------------------------------------------------------------------------
def _optics_configs(rng, n):
    N = _unit(rng.standard_normal((n, 3)))
    I = _unit(rng.standard_normal((n, 3)))
    d = np.sum(I * N, -1, keepdims=True)
    N = np.where(d > 0, -N, N)  # N faces the incoming ray
    eta = np.exp(rng.uniform(np.log(0.3), np.log(3.0), n))
    bias = rng.uniform(-0.2, 0.4, n)
    scale = rng.uniform(0.0, 1.5, n)
    power = np.exp(rng.uniform(np.log(0.2), np.log(8.0), n))
    m = max(n // 7, 1)  # ~15% extremes, in 12 kinds
    k = np.arange(m)
    kinds = k % 12
    z = np.array([0.0, 0.0, 1.0])
    for j, kind in zip(k, kinds, strict=True):
        if kind == 0:  # normal incidence exactly
            N[j], I[j] = z, -z
        elif kind == 1:  # grazing incidence exactly
            N[j], I[j] = z, np.array([1.0, 0.0, 0.0])
        elif kind in (2, 3, 4):  # TIR onset: eta > 1 at the critical angle, and 1e-9 either side
            N[j] = z
            eta[j] = 1.5
            s = 1 / 1.5 + (kind - 3) * 1e-9
            I[j] = np.array([s, 0.0, -np.sqrt(1 - s * s)])
        elif kind == 5:
            eta[j] = 1.0
        elif kind == 6:
            eta[j] = 1e-3
        elif kind == 7:
            eta[j] = 10.0
        elif kind == 8:
            power[j] = 1e-4
        elif kind == 9:
            power[j] = 200.0
        elif kind == 10:  # the clamp saturated (w > 1 or w < 0 everywhere)
            bias[j], scale[j] = (2.0, 1.0) if j % 2 else (-2.0, 0.5)
        else:  # normal incidence with power < 1 (d/dpower must be 0, not NaN)
            N[j], I[j], power[j] = z, -z, 0.5
    return I, N, eta, bias, scale, power


def _optics_fn(I, N, eta, bias, scale, power):
    R = de.reflect(I, N)
    T = de.refract(I, N, eta)
    w = de.fresnel_weight(I, N, bias, scale, power)
    return jnp.concatenate([R, T, w[..., None]], axis=-1)


@jax.jit
def _optics_step(args, tangents, ct):
    y, jv = jax.jvp(_optics_fn, args, tangents)
    _, pull = jax.vjp(_optics_fn, *args)
    # Every function here is elementwise over the batch: the VJP of row i depends on row i only.
    return _nonfinite_rows(y), _nonfinite_rows(jv), sum(_nonfinite_rows(g.reshape(g.shape[0], -1)) for g in pull(ct))


@jax.jit
def _optics_fd(args, tangents):
    _, jv = jax.jvp(_optics_fn, args, tangents)
    fp = _optics_fn(*jax.tree_util.tree_map(lambda a, t: a + FD_EPS * t, args, tangents))
    fm = _optics_fn(*jax.tree_util.tree_map(lambda a, t: a - FD_EPS * t, args, tangents))
    f0 = _optics_fn(*args)
    return jv, (fp - fm) / (2 * FD_EPS), (fp - f0) / FD_EPS, (f0 - fm) / FD_EPS


def _random_tangents(rng, arrays):
    return tuple(rng.standard_normal(np.shape(a)) for a in arrays)


def sweep_optics(n, dtype, fd_samples, seed):
    rng = np.random.default_rng(seed)
    cfg = _optics_configs(rng, n)
    dt = _dt(dtype)
    nf = np.zeros(3, np.int64)
    chunk = min(CHUNK, n)
    benign = (_unit(np.array([0.3, 0.2, -0.9])), np.array([0.0, 0.0, 1.0]), 0.7, 0.1, 0.8, 2.0)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        valid = sl.stop - sl.start
        # Pad the last chunk with a benign configuration: one compiled shape.
        args = tuple(
            np.concatenate([a[sl], np.broadcast_to(b, (chunk - valid,) + np.shape(a)[1:])]) for a, b in zip(cfg, benign, strict=True)
        )
        tang = _random_tangents(rng, args)
        ct = rng.standard_normal((chunk, 7))
        out = _optics_step(tuple(jnp.asarray(a, dt) for a in args), tuple(jnp.asarray(t, dt) for t in tang), jnp.asarray(ct, dt))
        nf += np.asarray([int(np.asarray(o)[:valid].sum()) for o in out])
    fd = None
    if dtype == "float64" and fd_samples:
        idx = rng.choice(n, min(fd_samples, n), replace=False)
        args = tuple(jnp.asarray(a[idx]) for a in cfg)
        tang = tuple(jnp.asarray(t) for t in _random_tangents(rng, args))
        err, excl, entries = _fd_errors(*_optics_fd(args, tang))
        fd = (float(err.max()), excl, entries, len(idx))
    return _row("optics", "reflect/refract/fresnel", dtype, n, n, nf, fd)


# -- sampling ------------------------------------------------------------------------------------
def _sampling_configs(rng, n):
    d = _unit(rng.standard_normal((n, 3))) * np.exp(rng.uniform(-1, 1, (n, 1)))
    lod = rng.uniform(-0.5, 3.5, n)
    m = max(n // 7, 1)
    corners = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], float)
    edges = np.array([[1, 1, 0], [1, -1, 0], [0, 1, 1], [0, -1, -1], [1, 0, -1], [-1, 0, 1]], float)
    for j in range(m):
        kind = j % 8
        if kind == 0:
            d[j] = 0.0
        elif kind == 1:
            d[j] = corners[j % 8]
        elif kind == 2:
            d[j] = corners[j % 8] + 1e-7 * rng.choice([-1.0, 1.0], 3)
        elif kind == 3:
            d[j] = edges[j % 6] * 0.8 + np.abs(edges[j % 6] == 0) * rng.uniform(-0.7, 0.7, 3)
        elif kind == 4:
            d[j] = edges[j % 6] * 0.8 + np.abs(edges[j % 6] == 0) * rng.uniform(-0.7, 0.7, 3) + 1e-7 * rng.choice([-1.0, 1.0], 3)
        elif kind == 5:
            d[j] = _unit(d[j]) * 1e-20  # tiny (a float32 value; float64 sees it as moderate)
        elif kind == 6:
            d[j] = _unit(d[j]) * (1e-3 if j % 2 else 1e3)
        else:
            lod[j] = float(j % 4)  # integer lod (a kink of the trilinear blend)
    return d, lod


def _sampler(filter, edges):
    def f(faces, dirs, lod):
        return de.sample(de.CubeMap(faces), dirs, filter, edges, lod=lod)

    return f


@eqx.filter_jit
def _sampling_step(f, args, tangents, ct):
    y, jv = jax.jvp(f, args, tangents)
    _, pull = jax.vjp(f, *args)
    g_faces, g_dirs, g_lod = pull(ct)
    # Per direction; the texel VJP is shared by the batch and counted once per chunk (row 0).
    nf_vjp = _nonfinite_rows(g_dirs) + _nonfinite_rows(g_lod[:, None])
    nf_vjp = nf_vjp.at[0].add(_nonfinite(g_faces))
    return _nonfinite_rows(y), _nonfinite_rows(jv), nf_vjp


@eqx.filter_jit
def _generic_fd(f, args, tangents):
    _, jv = jax.jvp(f, args, tangents)
    fp = f(*jax.tree_util.tree_map(lambda a, t: a + FD_EPS * t, args, tangents))
    fm = f(*jax.tree_util.tree_map(lambda a, t: a - FD_EPS * t, args, tangents))
    f0 = f(*args)
    return jv, (fp - fm) / (2 * FD_EPS), (fp - f0) / FD_EPS, (f0 - fm) / FD_EPS


_SAMPLERS = {m: _sampler(*m) for m in SAMPLING_MODES}


def sweep_sampling(n, dtype, fd_samples, seed, mode):
    rng = np.random.default_rng(seed)
    d, lod = _sampling_configs(rng, n)
    dt = _dt(dtype)
    faces = jnp.asarray(de.procedural_envmap(16, "studio").faces, dt)
    f = _SAMPLERS[mode]
    nf = np.zeros(3, np.int64)
    chunk = min(CHUNK, n)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        dd, ll = d[sl], lod[sl]
        valid = len(dd)
        if valid < chunk:  # pad with a benign direction: one compiled shape
            dd = np.concatenate([dd, np.tile([0.3, 0.5, 0.8], (chunk - valid, 1))])
            ll = np.concatenate([ll, np.full(chunk - valid, 0.5)])
        args = (faces, jnp.asarray(dd, dt), jnp.asarray(ll, dt))
        tang = (
            jnp.asarray(rng.standard_normal(faces.shape), dt),
            jnp.asarray(rng.standard_normal(dd.shape), dt),
            jnp.asarray(rng.standard_normal(ll.shape), dt),
        )
        ct = jnp.asarray(rng.standard_normal((chunk, 3)), dt)
        nf += np.asarray([int(np.asarray(o)[:valid].sum()) for o in _sampling_step(f, args, tang, ct)])
    fd = None
    if dtype == "float64" and fd_samples:
        idx = rng.choice(n, min(fd_samples, n), replace=False)
        args = (faces, jnp.asarray(d[idx]), jnp.asarray(lod[idx]))
        # Direction and lod tangents (the texel derivative is exact: sample is linear in them).
        # Directions of length 1e-3 .. 1e3 (and tiny ones) get steps relative to their length.
        length = np.linalg.norm(d[idx], axis=-1, keepdims=True)
        td = rng.standard_normal((len(idx), 3)) * np.where(length > 0, length, 1.0)
        tang = (jnp.zeros_like(faces), jnp.asarray(td), jnp.asarray(rng.standard_normal(len(idx))))
        err, excl, entries = _fd_errors(*_generic_fd(f, args, tang))
        fd = (float(err.max()), excl, entries, len(idx))
    return _row("sampling", f"{mode[0]}/{mode[1]}", dtype, n, n, nf, fd)


# -- render --------------------------------------------------------------------------------------
N_THETA = {"glass": 1, "fresnel": 4, "dispersion": 6, "mirror": 0, "glossy": 11, "dielectric": 1}
REFRACTING = ("glass", "fresnel", "dispersion", "dielectric")
SPHERE = de.Sphere()
LIGHTS = (de.Light((0.3, 1.0, 0.5), (1.0, 0.9, 0.8)), de.Light((2.0, 3.0, 4.0), (0.5, 0.5, 0.6), "point"))


def _base(model):
    """``(shading model, interfaces)`` of a row name (``"dielectric-2"``: the dielectric with two interfaces)."""
    base, _, itf = model.partition("-")
    return base, int(itf or 1)


def _unpack(model, theta):
    if model == "dielectric":
        return Dielectric(theta[0])
    if model == "glass":
        return de.Glass(theta[0])
    if model == "fresnel":
        return de.Fresnel(theta[0], theta[1], theta[2], theta[3])
    if model == "dispersion":
        return de.Dispersion(theta[:3], theta[3], theta[4], theta[5])
    if model == "glossy":
        return de.Glossy(theta[0], theta[1:4], theta[4:7], theta[7:10], theta[10])
    return de.Mirror()


def _render_configs(rng, model, p):
    """Parameter sets: material theta, sphere centre/radius, camera eye/basis; ~15% extremes."""
    model = _base(model)[0]
    k = N_THETA[model]
    theta = np.zeros((p, k))
    if model in REFRACTING:
        eta = np.exp(rng.uniform(np.log(0.4), np.log(1.6), p))
        spread = rng.uniform(0.0, 0.05, p)
        etas = eta[:, None] * (1 + spread[:, None] * np.array([-1.0, 0.0, 1.0])) if model == "dispersion" else eta[:, None]
        rest = np.stack([rng.uniform(-0.1, 0.3, p), rng.uniform(0.3, 1.5, p), np.exp(rng.uniform(np.log(0.3), np.log(8), p))], -1)
        theta = np.concatenate([etas, rest], -1)[:, :k]
    elif model == "glossy":
        theta = np.concatenate(
            [
                rng.uniform(0, 1, (p, 1)),
                rng.uniform(0, 0.2, (p, 3)),
                rng.uniform(0, 1, (p, 3)),
                rng.uniform(0, 1, (p, 3)),
                np.exp(rng.uniform(0, np.log(300), (p, 1))),
            ],
            -1,
        )
    scale = np.exp(rng.uniform(np.log(0.5), np.log(2.0), p))
    center = rng.uniform(-0.3, 0.3, (p, 3))
    radius = rng.uniform(0.6, 1.2, p)
    view = _unit(rng.standard_normal((p, 3)) * np.array([1.0, 0.5, 1.0]))
    dist = rng.uniform(2.5, 5.0, p)
    m = max(p // 7, 1)
    for j in range(m):
        kind = j % 10
        if kind == 0:
            scale[j] = 1e-3
        elif kind == 1:
            scale[j] = 1e3
        elif kind == 2 and model in REFRACTING:
            theta[j, : 3 if model == "dispersion" else 1] = 1.0  # eta exactly 1
        elif kind == 3 and model in REFRACTING:
            theta[j, : 3 if model == "dispersion" else 1] = (1e-3, 10.0)[j % 2]
        elif kind == 4 and model in REFRACTING:
            theta[j, : 3 if model == "dispersion" else 1] = 1.5  # eta > 1 from outside: TIR rims
        elif kind == 5 and model in ("fresnel", "dispersion"):
            theta[j, -1] = (1e-4, 200.0)[j % 2]
        elif kind == 6 and model in ("fresnel", "dispersion"):
            theta[j, -3:-1] = (2.0, 1.0) if j % 2 else (-2.0, 0.5)  # clamp saturated everywhere
        elif kind == 7 and model == "glossy":
            theta[j, 10] = (1e-4, 300.0)[j % 2]
        elif kind == 8:
            dist[j] = radius[j] * (1 + 1e-7)  # camera just off the surface (hits at t ~ 1e-7)
        elif kind == 9:
            center[j] = 0.0
            view[j] = np.array([0.0, 0.0, 1.0])  # the centre pixel looks at (near) normal incidence
    eye = (center + view * dist[:, None]) * scale[:, None]
    center = center * scale[:, None]
    radius = radius * scale
    f = _unit(center - eye)
    up = np.where(np.abs(f[:, 1:2]) > 0.99, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    r = _unit(np.cross(f, up))
    u = np.cross(r, f)
    basis = np.stack([r, u, -f], axis=1)
    x = np.concatenate([theta, center, radius[:, None]], -1)
    return x, eye, basis


def _render_fn(model, image, dtype):
    env = de.procedural_envmap(32, "studio", dtype=dtype)
    lights = jax.tree_util.tree_map(lambda a: a.astype(dtype) if eqx.is_array(a) else a, LIGHTS)
    model, interfaces = _base(model)
    k = N_THETA[model]

    def one(x, eye, basis):
        cam = de.Camera(eye, basis, 40.0, image, image)
        sphere = eqx.tree_at(lambda s: (s.center, s.radius), SPHERE, (x[k : k + 3], x[k + 3]))
        scene = de.Scene(cam, sphere, env, model=model, edges="seamless", lights=lights, interfaces=interfaces)
        return de.render(scene, _unpack(model, x[:k]))

    return jax.vmap(one)


_RENDER_FNS: dict = {}


def _render_fn_cached(model, image, dtype):
    key = (model, image, dtype)
    if key not in _RENDER_FNS:
        _RENDER_FNS[key] = _render_fn(model, image, dtype)
    return _RENDER_FNS[key]


@eqx.filter_jit
def _render_step(f, x, eye, basis, tx, ct):
    g = lambda x_: f(x_, eye, basis)  # noqa: E731  (vmapped: row i depends on parameter set i only)
    y, jv = jax.jvp(g, (x,), (tx,))
    _, pull = jax.vjp(g, x)
    return _nonfinite_rows(y), _nonfinite_rows(jv), _nonfinite_rows(pull(ct)[0])


def sweep_render(n, model, dtype, fd_samples, seed, image):
    rng = np.random.default_rng(seed)
    px = image * image
    p = max(n // px, 1)
    x, eye, basis = _render_configs(rng, model, p)
    dt = _dt(dtype)
    f = _render_fn_cached(model, image, dt)
    chunk = max(1, min(CHUNK // px, p))
    nf = np.zeros(3, np.int64)
    for s in range(0, p, chunk):
        sl = slice(s, min(s + chunk, p))
        xs, es, bs = x[sl], eye[sl], basis[sl]
        valid = len(xs)
        if valid < chunk:  # pad with copies of the last set (counts use the valid rows only)
            pad = chunk - valid
            xs, es, bs = (np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in (xs, es, bs))
        tx = rng.standard_normal(xs.shape)
        ct = rng.standard_normal((chunk, image, image, 3))
        out = _render_step(f, *(jnp.asarray(a, dt) for a in (xs, es, bs, tx, ct)))
        nf += np.asarray([int(np.asarray(o)[:valid].sum()) for o in out])
    fd = None
    if dtype == "float64" and fd_samples:
        idx = rng.choice(p, min(fd_samples, p), replace=False)
        xs, es, bs = (jnp.asarray(a[idx]) for a in (x, eye, basis))
        tx = _unit(rng.standard_normal(xs.shape))
        # Lengths scale with the scene (1e-3 .. 1e3): the centre/radius part of the step is
        # relative to the sphere's radius.
        tx[:, N_THETA[_base(model)[0]] :] *= x[idx, -1:]
        tx = jnp.asarray(tx)
        g = _FixedCamera(f, es, bs)
        err, excl, entries = _fd_errors(*_generic_fd(g, (xs,), (tx,)))
        fd = (float(err.max()), excl, entries, len(idx))
    return _row("render", model, dtype, p * px, p, nf, fd)


class _FixedCamera(eqx.Module):
    """``x -> f(x, eye, basis)`` as a pytree (the cameras are data, not a closure)."""

    f: object = eqx.field(static=True)
    eye: jax.Array
    basis: jax.Array

    def __call__(self, x):
        return self.f(x, self.eye, self.basis)


# -- kernel --------------------------------------------------------------------------------------
def _kernel_sets(rng, model, p):
    """``(p, 6)`` parameter sets (eta RGB, bias, scale, power), ~15% of them extremes."""
    eta = np.exp(rng.uniform(np.log(0.3), np.log(3.0), (p, 3)))
    if not model.startswith(("dispersion", "dielectric")):
        eta[:] = eta[:, :1]
    bias, scale = rng.uniform(-0.2, 0.4, p), rng.uniform(0.0, 1.5, p)
    power = np.exp(rng.uniform(np.log(0.2), np.log(8.0), p))
    for j in range(max(p // 7, 1)):
        kind = j % 8
        if kind < 4:
            eta[j] = (1.0, 1e-3, 10.0, 1.5)[kind]
        elif kind < 6:
            power[j] = (1e-4, 200.0)[kind - 4]
        else:  # the clamp saturated
            bias[j], scale[j] = (2.0, 1.0) if kind == 6 else (-2.0, 0.5)
    return np.concatenate([eta, np.stack([bias, scale, power], 1)], 1)


def _kernel_rays(rng, k, dtype):
    I, N, *_ = _optics_configs(rng, k)  # N faces the ray; normal and grazing incidence, TIR onset
    inside = rng.uniform(size=k) < 0.3
    mask = rng.uniform(size=k) < 0.9
    I[:4] = 0.0  # zero directions
    side = 32
    shape = (1, k // side, side)
    f = lambda a: jnp.asarray(a.reshape(shape + a.shape[1:]), dtype)  # noqa: E731
    outward = np.where(inside[:, None], -N, N)
    # Hit points on KERNEL_SPHERE with the outward normal there (the two-interface rows trace from them).
    position = np.asarray(KERNEL_SPHERE[:3]) + KERNEL_SPHERE[3] * outward
    hits = Hits(
        jnp.asarray(mask.reshape(shape)),
        f(np.ones(k)),
        f(position),
        f(outward),
        jnp.asarray((inside & mask).reshape(shape)),
        jnp.full(shape, -1, jnp.int32),
    )
    return f(I), hits


def _kernel_fn(model, tex, d, hits):
    if model in KERNEL_TWO.values():
        name, exit_mode = ("fresnel", "fresnel") if model.startswith("dispersion") else ("dielectric", "transmit")
        cfg = (name, "bilinear", "reflect", int(tex.sizes[0]), 4, exit_mode, kernel.REL_EPS)
        geo = (hits.position, jnp.asarray(KERNEL_SPHERE, d.dtype))

        def two(prm):
            return kernel._fused(cfg, d, hits.normal, hits.mask, hits.inside, tex.table, geo, prm)

        return jax.vmap(two)
    name = "fresnel" if model == "dispersion" else model

    def one(prm):
        eta = prm[:3] if model in ("dispersion", "dielectric") else prm[0]
        return kernel.shade_image(name, "bilinear", "reflect", tex, d, hits, eta, prm[3], prm[4], prm[5])

    return jax.vmap(one)


@eqx.filter_jit
def _kernel_step(model, tex, d, hits, x, tx, ct):
    g = _kernel_fn(model, tex, d, hits)
    y, jv = jax.jvp(g, (x,), (tx,))
    _, pull = jax.vjp(g, x)
    return _nonfinite_rows(y), _nonfinite_rows(jv), _nonfinite_rows(pull(ct)[0])


@eqx.filter_jit
def _pose_step(model, tex, d, hits, x, dn, dp, ds):
    """The two-interface rows' pose tangents (:func:`diffenv.kernel.pose_tangents`) per parameter
    set, along the geometry tangents ``dn``, ``dp`` ``(4, *rays, 3)`` and ``ds`` ``(4, 4)``."""
    name, exit_mode = ("fresnel", "fresnel") if model.startswith("dispersion") else ("dielectric", "transmit")
    cfg = (name, "bilinear", "reflect", int(tex.sizes[0]), 4, exit_mode, kernel.REL_EPS)
    geo = (hits.position, jnp.asarray(KERNEL_SPHERE, d.dtype))

    def one(prm):
        c = kernel.Case(cfg, d, hits.normal, hits.mask, hits.inside, tex.table, prm, geo)
        return kernel.pose_tangents(c, dn, dp, ds)[1]

    return _nonfinite_rows(jax.vmap(one)(x))


def sweep_kernel(n, model, dtype, fd_samples, seed):
    rng, pose_rng = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    p = max(n // KERNEL_RAYS, 1)
    dt = _dt(dtype)
    x = _kernel_sets(rng, model, p)
    faces = jnp.asarray(de.procedural_envmap(16, "studio").faces, dt)
    tex = prepare(de.CubeMap(faces), "bilinear", "seamless")
    chunk = max(1, min(CHUNK // KERNEL_RAYS, p))
    nf = np.zeros(3, np.int64)
    for s in range(0, p, chunk):
        xs = x[s : s + chunk]
        valid = len(xs)
        if valid < chunk:  # pad with copies of the last set (counts use the valid rows only)
            xs = np.concatenate([xs, np.repeat(xs[-1:], chunk - valid, 0)])
        d, hits = _kernel_rays(rng, KERNEL_RAYS, dt)
        tx = rng.standard_normal(xs.shape)
        ct = rng.standard_normal((chunk,) + d.shape[1:])
        out = _kernel_step(model, tex, d, hits, *(jnp.asarray(a, dt) for a in (xs, tx, ct)))
        nf += np.asarray([int(np.asarray(o)[:valid].sum()) for o in out])
        if model in KERNEL_TWO.values():  # the pose's tangents count with the JVPs
            # Their own generator: the other draws (and so the rows' other counts) stay as they were.
            dn, dp = (jnp.asarray(pose_rng.standard_normal((4, *d.shape)), dt) for _ in range(2))
            ds = jnp.asarray(pose_rng.standard_normal((4, 4)), dt).at[3].set(0.0)  # one slot without the sphere's
            nf[1] += int(np.asarray(_pose_step(model, tex, d, hits, jnp.asarray(xs, dt), dn, dp, ds))[:valid].sum())
    fd = None
    if dtype == "float64" and fd_samples:
        idx = rng.choice(p, min(fd_samples, p), replace=False)
        d, hits = _kernel_rays(rng, KERNEL_RAYS, dt)
        xs, tx = jnp.asarray(x[idx]), jnp.asarray(_unit(rng.standard_normal((len(idx), 6))))
        err, excl, entries = _fd_errors(*_generic_fd(_kernel_fn(model, tex, d, hits), (xs,), (tx,)))
        fd = (float(err.max()), excl, entries, len(idx))
    return _row("kernel", model, dtype, p * KERNEL_RAYS, p, nf, fd)


# -- driver --------------------------------------------------------------------------------------
def sweep(n=1_000_000, models=MODELS, dtypes=DTYPES, fd_samples=64, image=9, seed=0, stages=STAGES, log=None, modes=SAMPLING_MODES):
    """Run the sweep; returns one dict per table row (see the module docstring).

    ``n`` configurations per row; ``models`` (render, and kernel for those it covers) and ``modes`` ((filter, edges) pairs for
    sampling) select rows; ``fd_samples`` float64 configurations per row are FD-checked (0: none).
    Row keys: stage, name, dtype, configs, sets, nonfinite_value/_jvp/_vjp, nonfinite (their
    sum), fd_checked, fd_excluded, fd_entries, fd_max_rel_err (None without FD).
    """
    rows = []
    for dtype in dtypes:
        if "optics" in stages:
            rows.append(sweep_optics(n, dtype, fd_samples, seed))
            log and log(rows[-1])
        if "sampling" in stages:
            for mode in modes:
                rows.append(sweep_sampling(n, dtype, fd_samples, seed, mode))
                log and log(rows[-1])
        if "render" in stages:
            for model in models:
                rows.append(sweep_render(n, model, dtype, fd_samples, seed, image))
                log and log(rows[-1])
        if "kernel" in stages and kernel.active():
            kernel_models = [m for m in models if m in KERNEL_MODELS] + [KERNEL_TWO[m] for m in models if m in KERNEL_TWO]
            for model in kernel_models:
                rows.append(sweep_kernel(n, model, dtype, fd_samples, seed))
                log and log(rows[-1])
    return rows


def markdown(rows) -> str:
    head = ["stage", "model / mode", "dtype", "configs", "param sets", "NaN/Inf value", "NaN/Inf JVP", "NaN/Inf VJP"]
    head += ["FD checked", "FD entries excluded (kinks)", "max rel. err AD vs FD"]
    body = []
    for r in sorted(rows, key=lambda r: (STAGES.index(r["stage"]), r["name"], r["dtype"])):
        fd = "-" if r["fd_max_rel_err"] is None else f"{r['fd_max_rel_err']:.1e}"
        excl = "-" if r["fd_max_rel_err"] is None else f"{r['fd_excluded']} / {r['fd_entries']}"
        checked = "-" if r["fd_max_rel_err"] is None else str(r["fd_checked"])
        body.append([r["stage"], r["name"], r["dtype"], f"{r['configs']:,}", f"{r['sets']:,}", r["nonfinite_value"]])
        body[-1] += [r["nonfinite_jvp"], r["nonfinite_vjp"], checked, excl, fd]
    return markdown_table(head, body)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="configurations per table row (default 1,000,000)")
    ap.add_argument("--small", action="store_true", help="a quick run: --n 20000 --fd-samples 16")
    ap.add_argument("--fd-samples", type=int, default=64, help="float64 configurations compared with finite differences per row")
    ap.add_argument("--image", type=int, default=9, help="render image size (pixels per side; odd puts a pixel at the image centre)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    ap.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=DTYPES)
    ap.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    ap.add_argument("--quiet", action="store_true", help="print only the table")
    args = ap.parse_args(argv)
    if args.small:
        args.n, args.fd_samples = 20_000, 16
    t0 = time.time()

    def log(r):
        if not args.quiet:
            print(f"# {time.time() - t0:7.1f} s  {r['stage']:8s} {r['name']:24s} {r['dtype']}  non-finite {r['nonfinite']}", flush=True)

    rows = sweep(args.n, tuple(args.models), tuple(args.dtypes), args.fd_samples, args.image, args.seed, tuple(args.stages), log)
    print()
    print(markdown(rows))
    print()
    total, bad = sum(r["configs"] for r in rows), sum(r["nonfinite"] for r in rows)
    print(f"{len(rows)} rows, {total:,} configurations, {bad} non-finite entries, {time.time() - t0:.0f} s")
    return rows


if __name__ == "__main__":
    main()
