"""Rendering across several JAX devices: many views sharded by view, or one view sharded by rows.

Both functions build a one-axis :class:`jax.sharding.Mesh` over ``devices`` (default
``jax.devices()``, which spans every process after ``jax.distributed.initialize()``), place the
inputs with :class:`~jax.sharding.NamedSharding` and run one jitted program; XLA (GSPMD)
partitions it. Nothing here is CPU- or GPU-specific. See ``docs/scaling.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import Array, Float

from .errors import InputError
from .materials import make_params
from .render import GeometryPass, Scene, render
from .render import geometry_pass as primary_pass  # the function; `geometry_pass` is an argument name here

__all__ = ["device_mesh", "render_tiled", "render_views", "split_views"]


def device_mesh(devices: Sequence[jax.Device] | None = None, axis: str = "views") -> Mesh:
    """A one-axis mesh named ``axis`` over ``devices`` (default ``jax.devices()``, all processes).

    The axis type is ``Auto`` (XLA propagates shardings). ``jax.make_mesh`` defaults to
    ``Explicit`` axes in this JAX version, which would make shardings part of every array type
    inside the renderer; we ask for ``Auto`` explicitly. With one device the mesh is trivial and
    everything below runs as a plain ``vmap``/jit on that device.
    """
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise InputError("expected at least one device", field="devices")
    return jax.make_mesh((len(devices),), (axis,), axis_types=(AxisType.Auto,), devices=devices)


# --- structure checks ------------------------------------------------------------------------


def _leaf_sig(x):
    return (tuple(jnp.shape(x)), jnp.result_type(x)) if eqx.is_array_like(x) else (type(x),)


def _differs(a, b) -> bool:
    try:
        return bool(a != b)
    except Exception:  # e.g. an array in a static field: compare identity
        return a is not b


def _difference(a, b, path: str) -> str | None:
    """Where ``b`` differs from ``a`` in a way that stops stacking them (static field, type, shape)."""
    if type(a) is not type(b):
        return f"{path} is a {type(b).__name__}, not a {type(a).__name__}"
    if isinstance(a, eqx.Module):
        for f in dataclasses.fields(a):
            va, vb = getattr(a, f.name, None), getattr(b, f.name, None)
            sub = f"{path}.{f.name}"
            if f.metadata.get("static", False):
                if _differs(va, vb):
                    return f"static field {sub} is {vb!r}, not {va!r}"
            elif (d := _difference(va, vb, sub)) is not None:
                return d
        return None
    if isinstance(a, (tuple, list)):
        if len(a) != len(b):
            return f"{path} has {len(b)} entries, not {len(a)}"
        return next((d for i, (x, y) in enumerate(zip(a, b, strict=True)) if (d := _difference(x, y, f"{path}[{i}]"))), None)
    if isinstance(a, dict):
        if set(a) != set(b):
            return f"{path} has keys {sorted(b)}, not {sorted(a)}"
        return next((d for k in a if (d := _difference(a[k], b[k], f"{path}[{k!r}]"))), None)
    if a is None:
        return None
    if eqx.is_array_like(a):
        (sa, da), (sb, db) = _leaf_sig(a), _leaf_sig(b)
        if sa != sb or da != db:
            return f"{path} has shape {sb} {db}, not {sa} {da}"
        return None
    if jax.tree.structure(a) != jax.tree.structure(b):
        return f"{path} has pytree structure {jax.tree.structure(b)}, not {jax.tree.structure(a)}"
    return None


def split_views(items: list):
    """Stack per-view ``(scene, pass)`` pairs leaf by leaf; leaves that are the same object in every view stay shared.

    Returns ``(batched, shared)``: two pytrees of the items' structure with ``None`` where the
    other one holds the leaf (``eqx.combine`` merges them), ``batched`` leaves of shape ``(V, ...)``.
    """
    leaves0, treedef = jax.tree.flatten(items[0])
    per_view = [leaves0]
    for i, item in enumerate(items[1:], start=1):
        leaves, td = jax.tree.flatten(item)
        if td != treedef or any(_leaf_sig(x) != _leaf_sig(y) for x, y in zip(leaves0, leaves, strict=False)):
            (s0, p0), (s1, p1) = items[0], item
            why = _difference(s0, s1, "scene") or _difference(p0, p1, "pass") or f"pytree structure {td}, not {treedef}"
            raise InputError(
                f"view {i} differs from view 0: {why}; all views must share the model, options, static camera "
                "fields (width, height, fov_y, spp, seed), geometry type and array shapes",
                field="scenes",
            )
        per_view.append(leaves)
    batched, shared = [], []
    for j, x0 in enumerate(leaves0):
        if all(v[j] is x0 for v in per_view):
            batched.append(None)
            shared.append(x0)
        else:
            vals = [v[j] for v in per_view]
            if any(isinstance(x, jax.core.Tracer) for x in vals):
                batched.append(jnp.stack(vals))
            else:
                # Concrete leaves are stacked on the host and put on the device as they are:
                # jnp.stack, and jnp.asarray of a numpy array too (jax 0.10), compile one small
                # XLA program per leaf shape (a dozen per fit, 10-100 ms each on 2 cores).
                batched.append(jax.device_put(np.stack([np.asarray(x) for x in vals])))
            shared.append(None)
    return jax.tree.unflatten(treedef, batched), jax.tree.unflatten(treedef, shared)


def _place(tree, sharding):
    """``device_put`` the array leaves of ``tree`` (a no-op where they already have ``sharding``)."""
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if eqx.is_array(x) else x, tree)


def _check_pass(gp, camera, field):
    if not isinstance(gp, GeometryPass):
        raise InputError(f"expected a GeometryPass (from diffenv.geometry_pass), got {type(gp).__name__}", field=field)
    want = (camera.spp, camera.height, camera.width)
    if tuple(gp.directions.shape[:3]) != want:
        raise InputError(f"expected (spp, H, W) = {want} from the camera, got {tuple(gp.directions.shape[:3])}", field=field)


# --- many views ------------------------------------------------------------------------------


@eqx.filter_jit
def _render_stacked(index, batched, shared, params, out_sharding):
    # `index` (V,) is always mapped, so vmap has a batch axis even when every leaf is shared.
    def one(_, b):
        scene, gp = eqx.combine(b, shared)
        return render(scene, params, gp)

    return jax.lax.with_sharding_constraint(jax.vmap(one)(index, batched), out_sharding)


def render_views(
    scenes: Sequence[Scene],
    params=None,
    passes: Sequence[GeometryPass] | None = None,
    *,
    devices: Sequence[jax.Device] | None = None,
) -> Float[Array, "V H W 3"]:
    """Render ``V`` views of one scene structure, the views axis sharded across ``devices``.

    Args:
        scenes: ``V >= 1`` :class:`~diffenv.Scene` objects that differ only in array values
            (typically the camera's ``eye`` and ``basis``): the same model, options, geometry type
            and static camera fields (``width``, ``height``, ``fov_y``, ``spp``, ``seed``).
            A leaf that is the *same object* in every scene (e.g. one ``CubeMap`` reused) is
            replicated to every device once, not stacked; other leaves are stacked to ``(V, ...)``.
        params: one material pytree (or dict, or ``None`` for defaults) shared by all views,
            replicated to every device.
        passes: optional ``V`` :class:`~diffenv.GeometryPass` (``diffenv.geometry_pass`` of each scene),
            arrays ``(spp, H, W, ...)``; ``None`` traces inside the sharded program.
        devices: the devices to use (default ``jax.devices()``).

    Returns:
        ``(V, H, W, 3)`` images, ``out[v] == diffenv.render(scenes[v], params, passes[v])`` up to
        float rounding (the same operations, batched by ``vmap``). The views are padded to a
        multiple of the device count by repeating the last one; when ``V`` is a multiple already,
        the result stays sharded (``NamedSharding(mesh, P("views"))``: each device holds its own
        views). Otherwise the padded views are dropped after rendering, and since a ``jax.Array``
        cannot be unevenly sharded the result is then replicated on the mesh's devices. Either way
        nothing is copied to the host: call ``jax.device_get(out)`` (or ``np.asarray``) for that.
        With one device this is a plain jitted ``vmap``.

    Differentiable (forward and reverse mode) with respect to ``params``, the cube map and the
    per-view arrays, like :func:`~diffenv.render`; it may be called inside ``jax.jit``/``jax.grad``.

    Raises:
        InputError: no scenes, a wrong ``passes`` count or shape, or a view whose structure
            differs from view 0 (the message names the view and the field, e.g.
            ``view 2 differs from view 0: static field scene.camera.width is 32, not 24``).
    """
    scenes = list(scenes)
    if not scenes:
        raise InputError("expected at least one scene", field="scenes")
    for i, s in enumerate(scenes):
        if not isinstance(s, Scene):
            raise InputError(f"expected a Scene, got {type(s).__name__}", field=f"scenes[{i}]")
    if passes is not None:
        passes = list(passes)
        if len(passes) != len(scenes):
            raise InputError(f"expected one pass per scene ({len(scenes)}), got {len(passes)}", field="passes")
        for i, (s, gp) in enumerate(zip(scenes, passes, strict=True)):
            _check_pass(gp, s.camera, f"passes[{i}]")
    # Arrays, not Python floats: filter_jit would treat those as static (a recompile per value).
    params = make_params(scenes[0].model, params)
    mesh = device_mesh(devices, "views")
    V, n = len(scenes), mesh.size
    pad = -V % n
    items = [(s, None if passes is None else passes[i]) for i, s in enumerate(scenes)]
    items += [items[-1]] * pad  # repeat the last view; its outputs are dropped below
    batched, shared = split_views(items)
    views = NamedSharding(mesh, P("views"))
    index = jax.device_put(jnp.arange(len(items)), views)
    batched = _place(batched, views)
    shared = _place(shared, NamedSharding(mesh, P()))
    params = _place(params, NamedSharding(mesh, P()))
    out = _render_stacked(index, batched, shared, params, views)
    return out[:V] if pad else out


# --- one view, rows sharded ------------------------------------------------------------------


def _pad_rows(gp: GeometryPass, shape, pad: tuple[int, ...]) -> GeometryPass:
    """Append the rows ``pad`` (indices into axis 1) to every per-ray leaf ``(spp, H, W, ...)``."""
    if not pad:
        return gp
    idx = jnp.asarray(pad, jnp.int32)

    def f(x):
        if eqx.is_array(x) and x.ndim >= 3 and tuple(x.shape[:3]) == shape:
            return jnp.concatenate([x, jnp.take(x, idx, axis=1)], axis=1)
        return x

    return jax.tree.map(f, gp)


def _constrain_rows(gp: GeometryPass, shape, sharding) -> GeometryPass:
    def f(x):
        if eqx.is_array(x) and x.ndim >= 3 and tuple(x.shape[:3]) == shape:
            return jax.lax.with_sharding_constraint(x, sharding)
        return x

    return jax.tree.map(f, gp)


@eqx.filter_jit
def _render_rows(scene, params, gp, pad, row_sharding, out_sharding):
    cam = scene.camera
    if gp is None:
        gp = _pad_rows(primary_pass(scene), (cam.spp, cam.height, cam.width), pad)
    padded = (cam.spp, cam.height + len(pad), cam.width)
    gp = _constrain_rows(gp, padded, row_sharding)
    return jax.lax.with_sharding_constraint(render(scene, params, gp), out_sharding)


def render_tiled(
    scene: Scene,
    params=None,
    geometry_pass: GeometryPass | None = None,
    *,
    devices: Sequence[jax.Device] | None = None,
) -> Float[Array, "H W 3"]:
    """Render one view with its pixel rows sharded across ``devices``.

    Args:
        scene: the :class:`~diffenv.Scene`; it is replicated to every device.
        params: the material pytree (or dict, or ``None``), replicated.
        geometry_pass: optional ``diffenv.geometry_pass(scene)``, arrays ``(spp, H, W, ...)``; its H axis
            is sharded. ``None`` traces inside the sharded program.
        devices: the devices to use (default ``jax.devices()``).

    Returns:
        ``(H, W, 3)``, equal to ``diffenv.render(scene, params, geometry_pass)`` up to float
        rounding. ``H`` is padded to a multiple of the device count with extra rows that are
        dropped afterwards. The first extra row mirrors row ``H - 2``, so the trilinear
        footprint (a forward difference to the next row, backward at the last row) of the last
        real row is unchanged; XLA exchanges the neighbouring rows across tile boundaries. When
        ``H`` is a multiple of the device count the result stays sharded by rows
        (``NamedSharding(mesh, P("rows"))``); otherwise it is replicated on the mesh's devices
        after the crop (a ``jax.Array`` cannot be unevenly sharded). Use ``jax.device_get`` to
        copy it to the host. A one-row image is not split. With one device this is a plain jit.

    Raises:
        InputError: ``geometry_pass`` is not a pass of this camera's ``(spp, H, W)``.
    """
    if not isinstance(scene, Scene):
        raise InputError(f"expected a Scene, got {type(scene).__name__}", field="scene")
    cam = scene.camera
    if geometry_pass is not None:
        _check_pass(geometry_pass, cam, "geometry_pass")
    params = make_params(scene.model, params)
    mesh = device_mesh(devices, "rows")
    H, n = cam.height, mesh.size
    if H == 1:
        # One row cannot be split; padding it would also switch the trilinear footprint on.
        n_pad, row_spec, out_spec = 0, P(), P()
    else:
        n_pad, row_spec, out_spec = -H % n, P(None, "rows"), P("rows")
    # The first extra row mirrors row H-2: the forward difference into it is the exact negative of
    # the backward difference the unpadded last row uses, and the footprint takes its norm. Later
    # extra rows only affect other extra rows.
    pad = tuple([H - 2] + [H - 1] * (n_pad - 1)) if n_pad else ()
    rows = NamedSharding(mesh, row_spec)
    shape = (cam.spp, H, cam.width)
    if geometry_pass is not None:
        geometry_pass = _pad_rows(geometry_pass, shape, pad)
        padded = (cam.spp, H + n_pad, cam.width)
        geometry_pass = jax.tree.map(
            lambda x: jax.device_put(x, rows) if eqx.is_array(x) and x.ndim >= 3 and tuple(x.shape[:3]) == padded else x,
            geometry_pass,
        )
    scene = _place(scene, NamedSharding(mesh, P()))
    params = _place(params, NamedSharding(mesh, P()))
    out = _render_rows(scene, params, geometry_pass, pad, rows, NamedSharding(mesh, out_spec))
    return out[:H] if n_pad else out
