"""A view's normal-equation terms by the fused CPU kernel (:func:`fitting.normal.view_terms`'s fast path).

:func:`kernel_terms` returns ``(cost, J^T r, J^T J)`` of one view from the kernel's one pass over
the pixels where :func:`diffenv.kernel.case` covers the view, with the exposure's and the pose's
columns added here; ``None`` sends the view to the reference's forward derivatives.
:func:`pose_columns` gives the pose's columns, by the kernel's pose tangents
(:func:`diffenv.kernel.pose_tangents`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import diffenv
from diffenv import kernel

from .nuisance import apply_pose

__all__ = ["kernel_terms", "pose_columns"]


def kernel_terms(material_fn, u, scene, gp, tex, t, sw, unravel):
    """:func:`fitting.normal.view_terms` by the fused CPU kernel, or ``None`` where it does not apply: a view
    without a prepared pass or texture, targets of another dtype, or a case the kernel does not
    cover.

    The kernel returns the terms in the six material parameters ``prm`` (eta RGB, bias, scale,
    power) in one pass over the pixels (:func:`diffenv.kernel.normal_terms`); with
    ``A = d prm / d u`` (the reparametrisation, a ``(6, p)`` Jacobian without any rendering)
    ``g = A^T g_prm`` and ``H = A^T H_prm A``. With an exposure ``e`` (per channel) the image is
    ``e_c * colour_c``: the kernel gives the colours and their Jacobian in ``prm``
    (:func:`diffenv.kernel.image_and_jacobian`), and the terms are summed here, with
    ``d r / d u = sw (e_c d colour_c / d prm A + colour_c d e_c / d u)``.

    With a pose (``geometry.*`` nuisance entries) the geometry pass is recomputed for the posed
    object, the kernel gives the colours and their material columns there, and the pose's columns
    ``d colour / d u_pose`` (4 for a sphere) come from :func:`pose_columns`, the kernel's pose
    tangents.
    """
    z0 = unravel(u)
    out = material_fn(z0)
    material, nuisance = out if isinstance(out, tuple) else (out, None)
    nuisance = nuisance or {}
    pose = sorted(k for k in nuisance if k.startswith("geometry."))
    if set(nuisance) - {"exposure", *pose}:
        return None
    material = diffenv.make_params(scene.model, material)
    posed = scene
    if pose:
        posed = apply_pose(scene, nuisance)
        gp = diffenv.geometry_pass(posed)
    case = kernel.case(posed, material, gp, tex)
    # Targets or weights of another dtype would promote the reference's residuals: it runs then.
    if case is None or t.dtype != case.prm.dtype or sw.dtype != case.prm.dtype:
        return None

    def prm_of(v):
        m = material_fn(unravel(v))
        return kernel.param_vector(diffenv.make_params(scene.model, m[0] if isinstance(m, tuple) else m), case.prm.dtype)

    A = jax.jacfwd(prm_of)(u)
    if not nuisance:
        cost, g6, H6 = kernel.normal_terms(case, t, sw)
        return cost, A.T @ g6, A.T @ H6 @ A

    def gain_of(v):
        m = material_fn(unravel(v))
        gain = m[1].get("exposure", 1.0)
        return jnp.broadcast_to(jnp.asarray(gain, case.prm.dtype), (3,))

    e, B = gain_of(u), jax.jacfwd(gain_of)(u)  # (3,), (3, p)
    img, J6 = kernel.image_and_jacobian(case)  # (H, W, 3), (H, W, 3, 6)
    Jc = J6 @ A  # (H, W, 3, p): d colour / d u
    cols = pose_columns(material_fn, u, unravel, case, scene, pose) if pose else None
    if cols is not None:
        Jc = Jc.at[..., cols[0]].add(cols[1])
    r = sw[..., None] * (e * img - t)
    J = sw[..., None, None] * (e[:, None] * Jc + img[..., None] * B)  # (H, W, 3, p)
    return 0.5 * jnp.sum(r * r), jnp.einsum("hwcp,hwc->p", J, r), jnp.einsum("hwcp,hwcq->pq", J, J)


def pose_columns(material_fn, u, unravel, case, scene, pose):
    """``(idx, cols)``: the entries ``idx`` of ``u`` that the pose names ``pose`` hold and
    ``cols`` ``(H, W, 3, len(idx))``, d colour / d u along them with the material held at its
    value; ``None`` where ``u`` holds no pose entry (a pose given, not fitted).

    Forward mode, one tangent per pose entry: the geometry pass's own JVP gives the tangents of
    the normals (with two interfaces through a sphere, of the hit points and the sphere too), and
    the kernel carries them through the shading, four per pass
    (:func:`diffenv.kernel.pose_tangents`). ``case`` is the kernel's case of the posed view (given
    rays: :func:`kernel_terms` recomputes the pass).
    """
    from diffenv.kernelcall import sphere_vector

    z0 = unravel(u)
    names = sorted(z0)  # the order of ravel_pytree(z0), i.e. of u
    sizes = [int(np.prod(np.shape(z0[n]))) for n in names]
    start = dict(zip(names, np.cumsum([0] + sizes[:-1]).tolist(), strict=True))
    idx = [i for n, k in zip(names, sizes, strict=True) if n in pose for i in range(start[n], start[n] + k)]
    if not idx:
        return None
    idx = np.asarray(idx)
    eye = jnp.asarray(np.eye(u.shape[0])[idx], u.dtype)

    def posed_of(v):
        m = material_fn(unravel(v))
        return apply_pose(scene, {k: x for k, x in m[1].items() if k in pose})

    def pass_of(v):
        s = posed_of(v)
        gp = diffenv.geometry_pass(s)
        if not case.geo:  # one interface: the normals' tangents alone
            return gp.hits.normal, jnp.zeros(()), jnp.zeros(())
        return gp.hits.normal, gp.hits.position, sphere_vector(s.geometry)

    _, (dn, dpos, dsph) = jax.vmap(lambda e: jax.jvp(pass_of, (u,), (e,)), out_axes=(None, 0))(eye)
    dtype = case.prm.dtype
    _, cols = kernel.pose_tangents(case, dn.astype(dtype), dpos.astype(dtype), dsph.astype(dtype))
    return idx, cols
