"""The shader programs: the lecture's vertex and fragment programs, the viewer's ray caster and mesh pass.

The programs use the formulas of docs/conventions.md section 3 exactly as :mod:`diffenv.optics`
and :mod:`diffenv.shading` do (GLSL ``reflect``/``refract``, the lecture's Fresnel weight,
per-channel dispersion, the TIR policy, the facing normal and ``1/eta`` for rays arriving from
inside). Their text is in ``src/`` (see :mod:`diffenv.glsl.sources`); the values are written in
as :mod:`diffenv.glsl.format` describes.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..materials import Fresnel, make_params
from .format import declarations, dialect_name, float_literal, header, vec3_literal
from .geometry import hit_object_glsl
from .params import model_declarations, raycast_declarations, viewer_params
from .sources import fill, source

__all__ = ["REL_EPS", "fragment_program", "mesh_programs", "phong_glsl", "raycast_program", "vertex_program"]

REL_EPS = 1e-5  # diffenv.shading.trace_through's default surface offset (relative to the object scale)


def phong_glsl(lights) -> str:
    """``diffenv.optics.phong`` in GLSL with the scene's lights (a sequence of :class:`diffenv.Light`) written in.

    Directional light vectors are normalised here; with no lights Phong is the ambient term alone.
    """
    if len(lights) == 0:
        return source("phong_ambient.glsl")
    vecs, cols = [], []
    for lt in lights:
        v = np.asarray(lt.vector, dtype=np.float64)
        if lt.kind == "directional":
            v = v / max(np.linalg.norm(v), 1e-300)
        w = "1.0" if lt.kind == "point" else "0.0"
        vecs.append(f"vec4({float_literal(v[0])}, {float_literal(v[1])}, {float_literal(v[2])}, {w})")
        cols.append(vec3_literal(np.asarray(lt.color)))
    return fill("phong.glsl", NUM_LIGHTS=str(len(lights)), LIGHT_VECTORS=", ".join(vecs), LIGHT_COLORS=", ".join(cols))


def vertex_program(version: str = "glsl300es") -> str:
    """The lecture's vertex program: world-space position and normal for the fragment program."""
    return fill("environment.vert", HEADER=header(version, "vert"))


def _refraction_lookup(tir: str) -> str:
    if tir == "reflect":
        return fill("refraction_lookup.glsl", TIR_COMMENT="TIR: the reflected colour (diffenv's default)", TIR_COLOR="fallback")
    return fill("refraction_lookup.glsl", TIR_COMMENT='TIR: black (tir="black")', TIR_COLOR="vec3(0.0)")


# The dielectric program's colour, for a scalar eta and (True) an RGB one: one refraction per channel.
_DIELECTRIC_COLOR = {
    False: "    float eta = inside ? 1.0 / eta_ratio : eta_ratio;\n    vec3 color = dielectric_color(eye_to_point, n, eta, reflection);\n",
    True: (
        "    vec3 eta = inside ? 1.0 / eta_ratio : eta_ratio;\n"
        "    // One refraction (and one Fresnel weight) per channel: channel c uses eta[c].\n"
        "    vec3 color = vec3(dielectric_color(eye_to_point, n, eta.r, reflection).r,\n"
        "                      dielectric_color(eye_to_point, n, eta.g, reflection).g,\n"
        "                      dielectric_color(eye_to_point, n, eta.b, reflection).b);\n"
    ),
}


def fragment_program(model: str, params=None, *, version: str = "glsl300es", lights=(), tir: str = "reflect", note=None) -> str:
    """The lecture's fragment program for ``model`` with the values of ``params`` written in.

    Models: ``mirror``, ``glossy``, ``glass``, ``fresnel``, ``dispersion``, ``dielectric`` (one
    interface: ``F * reflection + (1 - F) * refraction`` with the exact Fresnel ``F`` of
    docs/conventions.md §3.8; the chain of two interfaces is in :func:`raycast_program`). Inputs are the vertex
    program's world-space ``position`` and ``normal``; uniforms ``eye`` (world-space eye
    position) and ``env`` (the cube map). Beyond the lecture, it follows diffenv's rules for a
    ray arriving from inside (a back face: flipped normal and ``1/eta``) and its TIR policy
    (``tir``: ``"reflect"`` or ``"black"``); an RGB ``eta`` (of any refracting model) refracts
    per channel. ``note(name)`` gives the comment written after each value.
    """
    if model not in ("mirror", "glossy", "glass", "fresnel", "dispersion", "dielectric"):
        raise InputError(f"no fragment program for model {model!r}", field="model")
    p = make_params(model, params)
    head = header(version, "frag")
    decls = declarations(version, model_declarations(model, p, note or (lambda name: "")))
    common = {"HEADER": head, "DIALECT": dialect_name(version), "OPTICS": source("optics.glsl")}
    if model == "mirror":
        return fill("mirror.frag", **common)
    if model == "glossy":
        return fill("glossy.frag", DECLS=decls, PHONG=phong_glsl(lights), **common)
    if model == "dielectric":
        return fill("dielectric.frag", MODEL=model, DECLS=decls, ETA_COLOR=_DIELECTRIC_COLOR[np.asarray(p.eta).ndim == 1], **common)
    name = ("fresnel" if isinstance(p, Fresnel) else "refraction") + ("_rgb" if np.asarray(p.eta).ndim == 1 else "")
    return fill(f"{name}.frag", MODEL=model, DECLS=decls, REFRACTION_LOOKUP=_refraction_lookup(tir), **common)


def _raycast_fragment(scene, params, version, alternatives, uniforms, main) -> str:
    """The ray-casting fragment program with ``main`` (a source file name) as its ``main``."""
    cam = scene.camera
    basis = np.asarray(cam.basis, np.float64)
    geo_src, obj_scale = hit_object_glsl(scene.geometry)
    pbm = viewer_params(scene.model, params, alternatives)
    cam_decls = [
        ("vec3", "cam_eye", np.asarray(cam.eye), "eye position"),
        ("vec3", "cam_right", basis[0], "camera basis (gluLookAt): right"),
        ("vec3", "cam_up", basis[1], "up"),
        ("vec3", "cam_back", basis[2], "backward (the camera looks along -cam_back)"),
        ("float", "tan_half_fov", math.tan(math.radians(cam.fov_y) / 2), f"tan(fov_y / 2), fov_y = {cam.fov_y:g} degrees"),
    ]
    return fill(
        "raycast.frag",
        HEADER=header(version, "frag"),
        DIALECT=dialect_name(version),
        CAMERA_DECLS=declarations(version, cam_decls, uniforms=uniforms),
        MATERIAL_DECLS=declarations(version, raycast_declarations(scene, pbm, scene.model), uniforms=uniforms),
        MAX_BOUNCES=str(int(scene.max_bounces)),
        REL_EPS=float_literal(REL_EPS),
        OBJECT_SCALE=float_literal(obj_scale),
        OPTICS=source("optics.glsl"),
        PHONG=phong_glsl(scene.lights),
        GEOMETRY=geo_src,
        SHADE=source("shade.glsl"),
        MAIN=source(main),
    )


def raycast_program(scene, params=None, *, version: str = "glsl300es", alternatives=None, uniforms: bool = False) -> tuple[str, str]:
    """The viewer's ray-casting programs ``(vertex, fragment)`` for the scene's analytic object.

    The fragment program casts one ray per pixel through its centre with diffenv's camera model
    (``gl_FragCoord`` is the pixel centre; row 0 of diffenv's image is the top, i.e. the highest
    ``gl_FragCoord.y``): ``d = normalize(x*cam_right + y*cam_up - cam_back)``, ``x = (2*px/W -
    1)*tan(fov_y/2)*W/H``, ``y = (2*py/H - 1)*tan(fov_y/2)``. It intersects the object with
    diffenv's algorithm, shades hits with the material (uniform ``model`` switches it) and shows
    the environment along missed rays. The camera and the material are written in as defaults
    (``uniforms=True``: plain uniforms in ES 3.00, as the viewer sets them). The vertex program
    draws one full-screen triangle (``glDrawArrays(GL_TRIANGLES, 0, 3)``, no attributes). A mesh
    or no object gives a program that shows only the environment.
    """
    frag = _raycast_fragment(scene, params, version, alternatives, uniforms, "raycast_main.frag")
    return fill("raycast.vert", HEADER=header(version, "vert")), frag


def mesh_programs(scene, params=None, alternatives=None) -> tuple[str, str]:
    """The viewer's mesh pass ``(vertex, fragment)`` in GLSL ES 3.00, the material as plain uniforms.

    Rasterisation only decides which triangle covers a pixel: the fragment program intersects
    the pixel's own ray (the ray caster's ``camera_ray``) with that triangle, as
    :class:`diffenv.Mesh` does (Moller-Trumbore, barycentric vertex normals, the smooth-normal
    flip rule, inside from the geometric normal), so rasteriser sub-pixel snapping does not move
    the shading. Every vertex carries its triangle's three corners and normals as flat attributes
    (locations 1-6, after the position at 0).
    """
    frag = _raycast_fragment(scene, params, "glsl300es", alternatives, True, "mesh_main.frag")
    return source("mesh.vert"), frag
