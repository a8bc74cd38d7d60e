"""A view's normal-equation terms by the fused CPU kernel (:func:`fitting.normal.view_terms`'s fast path).

:func:`kernel_terms` returns ``(cost, J^T r, J^T J)`` of one view from the kernel's one pass over
the pixels where :func:`diffenv.kernel.case` covers the view, with the exposure's and the pose's
columns added here; ``None`` sends the view to the reference's forward derivatives.
:func:`posed_pass` gives the posed geometry pass and its tangents, which the kernel's pose
tangents (:func:`diffenv.kernel.pose_tangents`) carry into the pose's columns.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import diffenv
from diffenv import kernel

from .nuisance import apply_pose
from .params import flat_indices

__all__ = ["kernel_terms", "posed_pass"]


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
    object with its forward derivatives (:func:`posed_pass`), the kernel gives the colours and
    their material columns there, and the pose's columns ``d colour / d u_pose`` (4 for a sphere)
    are those tangents carried through the shading by the kernel
    (:func:`diffenv.kernel.pose_tangents`, four per pass).
    """
    z0 = unravel(u)
    out = material_fn(z0)
    material, nuisance = out if isinstance(out, tuple) else (out, None)
    nuisance = nuisance or {}
    pose = sorted(k for k in nuisance if k.startswith("geometry."))
    if set(nuisance) - {"exposure", *pose}:
        return None
    material = diffenv.make_params(scene.model, material)
    posed, tangents = scene, None
    if pose:
        posed = apply_pose(scene, nuisance)
        gp, tangents = posed_pass(material_fn, u, unravel, scene, pose)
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
    if tangents is not None:  # the pose's columns: its tangents carried through the shading by the kernel
        idx, dn, dpos, dsph = tangents
        dt = case.prm.dtype
        Jc = Jc.at[..., idx].add(kernel.pose_tangents(case, dn.astype(dt), dpos.astype(dt), dsph.astype(dt))[1])
    r = sw[..., None] * (e * img - t)
    J = sw[..., None, None] * (e[:, None] * Jc + img[..., None] * B)  # (H, W, 3, p)
    return 0.5 * jnp.sum(r * r), jnp.einsum("hwcp,hwc->p", J, r), jnp.einsum("hwcp,hwcq->pq", J, J)


def posed_pass(material_fn, u, unravel, scene, pose):
    """``(gp, tangents)``: the geometry pass of ``scene`` with the pose entries ``pose`` of the
    nuisance applied, and its forward derivatives along the entries of ``u`` that the pose holds:
    ``(idx, dnormal, dposition, dsphere)`` (one tangent per entry ``idx``: of the outward normals,
    the hit points and, for a sphere, its centre and radius), or ``None`` where ``u`` holds no
    pose entry (a pose given, not fitted). One trace: the pass is the JVP's primal.
    """
    from diffenv.kernelcall import sphere_vector

    def pass_of(v):
        m = material_fn(unravel(v))
        s = apply_pose(scene, {k: x for k, x in m[1].items() if k in pose})
        gp = diffenv.geometry_pass(s)
        sphere = sphere_vector(s.geometry) if isinstance(s.geometry, diffenv.Sphere) else jnp.zeros(())
        return (gp.hits.normal, gp.hits.position, sphere), gp

    idx = flat_indices(unravel(u), pose)
    if not len(idx):
        return pass_of(u)[1], None
    eye = jnp.asarray(np.eye(u.shape[0])[idx], u.dtype)
    _, (dn, dpos, dsph), gp = jax.vmap(lambda e: jax.jvp(pass_of, (u,), (e,), has_aux=True), out_axes=(None, 0, None))(eye)
    return gp, (idx, dn, dpos, dsph)
