"""GLSL parity: the lecture's shader programs and a WebGL2 viewer page, built from a Scene and a material.

Everything here is pure string building (plus PNG encoding of the cube-map faces for the page):
no files are written and no browser is started; the command line (``diffenv export-glsl`` and
``diffenv view``) does that.

The programs use the formulas of DESIGN.md section 3 exactly as :mod:`diffenv.optics` and
:mod:`diffenv.shading` do (GLSL ``reflect``/``refract``, the lecture's Fresnel weight, per-channel
dispersion, the TIR policy, the facing normal and ``1/eta`` for rays arriving from inside), and the
viewer casts rays with the camera model of :class:`diffenv.Camera` (gluLookAt basis, ``fov_y``,
pixel centres). Cube-map faces are uploaded top row first with no flips
(``UNPACK_FLIP_Y_WEBGL = false``) to ``TEXTURE_CUBE_MAP_POSITIVE_X + i``, which is the face rule of
DESIGN.md section 2. WebGL2 cube maps are always filtered seamlessly, so the viewer matches
``edges="seamless"``.

Two GLSL dialects are produced: GLSL ES 3.00 (WebGL2, GLES 3) and GLSL 3.30 core (desktop GL).
The material values are written in: in 3.30 as uniform initializers (``uniform float eta_ratio =
0.66;``), in ES 3.00 (which forbids uniform initializers) as constants, switched to plain uniforms
by ``#define DIFFENV_UNIFORMS`` after the ``#version`` line.
"""

from __future__ import annotations

import base64
import html as _html
import json
import math

import numpy as np

from .errors import InputError
from .geometry import Mesh, Plane, Sphere, Torus
from .materials import MODELS, Fresnel, make_params, params_to_dict

__all__ = [
    "VERSIONS",
    "VIEWER_MODELS",
    "compile_check_html",
    "export_glsl",
    "face_pngs",
    "fragment_program",
    "raycast_program",
    "vertex_program",
    "viewer_html",
    "viewer_params",
]

VERSIONS = ("glsl300es", "glsl330")
# The viewer's model switch, in order; the integer codes are the shader's `model` uniform.
VIEWER_MODELS = ("skybox", "mirror", "glass", "fresnel", "dispersion", "glossy")
_MODEL_CODE = {m: i for i, m in enumerate(VIEWER_MODELS)}
REL_EPS = 1e-5  # diffenv.shading.trace_through's default surface offset (relative to the object scale)


# ------------------------------------------------------------------------------------------------
# Number and declaration formatting
# ------------------------------------------------------------------------------------------------
def _f(x) -> str:
    """A GLSL float literal (always with a decimal point; 9 significant digits round-trip float32)."""
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot write a non-finite value ({x}) into a shader")
    s = f"{x:.9g}"
    if "e" in s:
        mant, exp = s.split("e")
        if "." not in mant:
            mant += ".0"
        return f"{mant}e{int(exp)}"
    return s if "." in s else s + ".0"


def _v3(v) -> str:
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    return f"vec3({_f(v[0])}, {_f(v[1])}, {_f(v[2])})"


def _lit(kind: str, value) -> str:
    if kind == "float":
        return _f(value)
    if kind == "vec3":
        return _v3(value)
    if kind == "int":
        return str(int(value))
    if kind == "bool":
        return "true" if value else "false"
    raise AssertionError(kind)


def _header(version: str, stage: str) -> str:
    if version == "glsl300es":
        head = "#version 300 es\n"
        if stage == "frag":
            head += "precision highp float;\nprecision highp int;\nprecision highp samplerCube;\n"
        else:
            head += "precision highp float;\n"
        return head
    if version == "glsl330":
        return "#version 330 core\n"
    raise ValueError(f"version must be one of {VERSIONS}, got {version!r}")


def _decls(version: str, decls, *, uniforms: bool = False) -> str:
    """Material declarations ``(type, name, value, comment)``: defaults written in (see the module docstring).

    ``uniforms=True`` (the viewer) makes ES 3.00 declare plain uniforms (the page sets them).
    """
    if not decls:
        return ""
    width = max(len(f"{t} {n}") for t, n, _, _ in decls)

    def line(prefix, t, n, v, c, init):
        body = f"{prefix}{t} {n}" + (f" = {_lit(t, v)}" if init else "") + ";"
        return f"{body:<{width + 30}} // {c}" if c else body

    if version == "glsl330":
        return "\n".join(line("uniform ", t, n, v, c, True) for t, n, v, c in decls) + "\n"
    uni = "\n".join(line("uniform ", t, n, v, "", False) for t, n, v, c in decls)
    const = "\n".join(line("const ", t, n, v, c, True) for t, n, v, c in decls)
    if uniforms:
        return uni + "\n"
    return (
        "// The fitted values are written in as constants (GLSL ES forbids uniform initializers);\n"
        "// add `#define DIFFENV_UNIFORMS` after the #version line to make them uniforms instead.\n"
        f"#ifdef DIFFENV_UNIFORMS\n{uni}\n#else\n{const}\n#endif\n"
    )


# ------------------------------------------------------------------------------------------------
# Parameters per model (the fitted model's own, and values derived from them for the others)
# ------------------------------------------------------------------------------------------------
def _scalar_eta(eta):
    e = np.asarray(eta, dtype=np.float64)
    return float(e) if e.ndim == 0 else float(e.mean())


def viewer_params(model: str, params=None, alternatives: dict | None = None) -> dict:
    """The material of every model of the viewer's switch, as ``{model: params pytree}``.

    ``model``'s own entry is ``params`` (``make_params`` defaults where absent); the others take
    what they share with it (``eta``; ``bias``, ``scale``, ``power``; the Phong terms), else
    their class defaults: a scalar-``eta`` model seen from dispersion takes the mean of the RGB
    ``eta``, dispersion seen from a scalar ``eta`` repeats it per channel. ``alternatives``
    (``{model: params}``) replaces entries.
    """
    base = make_params(model, params)
    d = params_to_dict(base)
    out = {}
    for m in VIEWER_MODELS:
        if m == model:
            out[m] = base
            continue
        cls = MODELS[m]
        kw = {}
        if "eta" in cls.names and "eta" in d:
            e = np.asarray(d["eta"], dtype=np.float64)
            if m == "dispersion":
                kw["eta"] = np.broadcast_to(e, (3,)).tolist()
            else:
                kw["eta"] = _scalar_eta(e) if model == "dispersion" else e.tolist()
        for k in ("bias", "scale", "power", "w", "ambient", "diffuse", "specular", "shininess"):
            if k in cls.names and k in d:
                kw[k] = d[k]
        out[m] = make_params(m, kw)
    for m, p in (alternatives or {}).items():
        out[m] = make_params(m, p)
    return out


def _noter(m: str, model: str, alternatives, word: str, stderr):
    """The comment for parameter ``name`` of model ``m``: where its value comes from."""
    base = MODELS[model].names

    def note(name):
        if alternatives and m in alternatives:
            return "given"
        if m == model:
            return f"{word}{_fmt_stderr(stderr, name)}"
        if name in base:
            extra = " (mean of the RGB eta)" if name == "eta" and model == "dispersion" and m != "dispersion" else ""
            return f"{word} {model} value{extra}"
        return "diffenv default"

    return note


def _fmt_stderr(stderr, name):
    if not stderr or stderr.get(name) is None:
        return ""
    v = np.asarray(stderr[name], dtype=np.float64)
    if v.ndim == 0:
        return f" +- {v:.3g}"
    return " +- (" + ", ".join(f"{x:.3g}" for x in v.ravel()) + ")"


# ------------------------------------------------------------------------------------------------
# GLSL building blocks (shared by the exported programs and the viewer)
# ------------------------------------------------------------------------------------------------
_OPTICS = """\
// ---- diffenv optics (DESIGN.md section 3; the same formulas as diffenv.optics) ----
// GLSL refract's k: k < 0 is total internal reflection (refract returns vec3(0) there).
float refract_k(vec3 I, vec3 N, float eta) {
    float d = dot(N, I);
    return 1.0 - eta * eta * (1.0 - d * d);
}

// The lecture's Fresnel weight (its shader code; the slide's typeset formula has a typo):
// w = clamp(bias + scale * pow(1 + dot(N, I), power), 0, 1). pow's base is clamped at 0
// (GLSL pow is undefined for negative bases); pow(0, p) = 0 for p > 0, 1 for p = 0.
float fresnel_weight(vec3 I, vec3 N, float bias, float scale, float power) {
    float base = 1.0 + dot(N, I);
    float p = base > 0.0 ? pow(base, power) : (power == 0.0 ? 1.0 : 0.0);
    return clamp(bias + scale * p, 0.0, 1.0);
}
"""


def _phong_glsl(lights) -> str:
    """``diffenv.optics.phong`` with the scene's lights written in as constants."""
    n = len(lights)
    head = (
        "// Phong (diffenv.optics.phong): ambient + sum_lights color * (diffuse*max(N.L, 0)\n"
        "// + specular*max(R.V, 0)^shininess), R = reflect(-L, N), specular only where N.L > 0.\n"
    )
    if n == 0:
        return (
            head
            + "// The scene has no lights: Phong is the ambient term alone.\n"
            + (
                "vec3 phong(vec3 P, vec3 N, vec3 V, vec3 ambient_c, vec3 diffuse_c, vec3 specular_c, float shininess_c) {\n"
                "    return ambient_c;\n}\n"
            )
        )
    vecs, cols = [], []
    for lt in lights:
        v = np.asarray(lt.vector, dtype=np.float64)
        if lt.kind == "directional":
            v = v / max(np.linalg.norm(v), 1e-300)
        vecs.append(f"vec4({_f(v[0])}, {_f(v[1])}, {_f(v[2])}, {'1.0' if lt.kind == 'point' else '0.0'})")
        cols.append(_v3(np.asarray(lt.color)))
    return head + (
        f"const int NUM_LIGHTS = {n};\n"
        f"// xyz: position (w = 1, point light) or unit direction towards the light (w = 0, directional).\n"
        f"const vec4 LIGHT_VECTOR[{n}] = vec4[{n}]({', '.join(vecs)});\n"
        f"const vec3 LIGHT_COLOR[{n}] = vec3[{n}]({', '.join(cols)});\n"
        "vec3 phong(vec3 P, vec3 N, vec3 V, vec3 ambient_c, vec3 diffuse_c, vec3 specular_c, float shininess_c) {\n"
        "    vec3 color = ambient_c;\n"
        "    for (int i = 0; i < NUM_LIGHTS; ++i) {\n"
        "        vec3 to_light = LIGHT_VECTOR[i].w > 0.5 ? LIGHT_VECTOR[i].xyz - P : LIGHT_VECTOR[i].xyz;\n"
        "        vec3 L = dot(to_light, to_light) > 0.0 ? normalize(to_light) : vec3(0.0);\n"
        "        float ndl = dot(N, L);\n"
        "        vec3 R = reflect(-L, N);\n"
        "        float rv = max(dot(R, V), 0.0);\n"
        "        float spec = ndl > 0.0 ? (rv > 0.0 ? pow(rv, shininess_c) : (shininess_c == 0.0 ? 1.0 : 0.0)) : 0.0;\n"
        "        color += LIGHT_COLOR[i] * (diffuse_c * max(ndl, 0.0) + specular_c * spec);\n"
        "    }\n"
        "    return color;\n"
        "}\n"
    )


def _tir_comment(tir):
    return "TIR: the reflected colour (diffenv's default)" if tir == "reflect" else 'TIR: black (tir="black")'


# ------------------------------------------------------------------------------------------------
# The lecture's raster programs (vertex program + one fragment program per model)
# ------------------------------------------------------------------------------------------------
def vertex_program(version: str = "glsl300es") -> str:
    """The lecture's vertex program: world-space position and normal for the fragment program."""
    return _header(version, "vert") + (
        "// diffenv export: the lecture's vertex program. Everything is shaded in world space, so the\n"
        "// program gets the model matrix alone (the view matrix goes into view_projection).\n"
        "uniform mat4 model_matrix;     // object -> world\n"
        "uniform mat3 normal_matrix;    // transpose(inverse(mat3(model_matrix)))\n"
        "uniform mat4 view_projection;  // world -> clip: projection * view (gluLookAt)\n"
        "layout(location = 0) in vec3 vertex_position;\n"
        "layout(location = 1) in vec3 vertex_normal;\n"
        "out vec3 position;             // world-space position of the fragment\n"
        "out vec3 normal;               // world-space normal of the fragment\n"
        "void main() {\n"
        "    vec4 p = model_matrix * vec4(vertex_position, 1.0);\n"
        "    position = p.xyz;\n"
        "    normal = normal_matrix * vertex_normal;\n"
        "    gl_Position = view_projection * p;\n"
        "}\n"
    )


def _model_decls(m: str, p, note=lambda name: ""):
    """Declarations ``(type, name, value, comment)`` of model ``m``'s uniforms, with the lecture's names."""
    if m in ("skybox", "mirror"):
        return []
    if m == "glossy":
        return [
            ("float", "glossy_weight", float(p.w), note("w") + " (the mirror weight w)"),
            ("vec3", "ambient", np.asarray(p.ambient), note("ambient")),
            ("vec3", "diffuse", np.asarray(p.diffuse), note("diffuse")),
            ("vec3", "specular", np.asarray(p.specular), note("specular")),
            ("float", "shininess", float(p.shininess), note("shininess")),
        ]
    eta = np.asarray(p.eta, dtype=np.float64)
    out = [("float" if eta.ndim == 0 else "vec3", "eta_ratio", eta, note("eta") + "; n_incident / n_transmitted")]
    if isinstance(p, Fresnel):
        out += [
            ("float", "fresnel_bias", float(p.bias), note("bias")),
            ("float", "fresnel_scale", float(p.scale), note("scale")),
            ("float", "fresnel_power", float(p.power), note("power")),
        ]
    return out


_FRAG_BODIES = {
    "mirror": """\
    vec3 reflected = reflect(eye_to_point, n);
    frag_color = vec4(texture(env, reflected).rgb, 1.0);
""",
    "glossy": """\
    vec3 reflected = reflect(eye_to_point, n);
    vec3 mirror = texture(env, reflected).rgb;
    vec3 lit = phong(position, n, -eye_to_point, ambient, diffuse, specular, shininess);
    frag_color = vec4(glossy_weight * mirror + (1.0 - glossy_weight) * lit, 1.0);
""",
}


def _refraction_fn(tir: str) -> str:
    fallback = "fallback" if tir == "reflect" else "vec3(0.0)"
    return f"""\
// Refraction lookup along refract(I, N, eta); {_tir_comment(tir)}.
vec3 refraction_lookup(vec3 I, vec3 N, float eta, vec3 fallback) {{
    if (refract_k(I, N, eta) < 0.0) return {fallback};
    return texture(env, refract(I, N, eta)).rgb;
}}
"""


def fragment_program(model: str, params=None, *, version: str = "glsl300es", lights=(), tir: str = "reflect", note=None) -> str:
    """The lecture's fragment program for ``model`` with the values of ``params`` written in.

    Models: ``mirror``, ``glossy``, ``glass``, ``fresnel``, ``dispersion``. Inputs are the vertex
    program's world-space ``position`` and ``normal``; uniforms ``eye`` (world-space eye
    position) and ``env`` (the cube map). Beyond the lecture, it follows diffenv's rules for a
    ray arriving from inside (a back face: flipped normal and ``1/eta``) and its TIR policy.
    ``note(name)`` gives the comment written after each value.
    """
    if model not in ("mirror", "glossy", "glass", "fresnel", "dispersion"):
        raise InputError(f"no fragment program for model {model!r}", field="model")
    p = make_params(model, params)
    decls = _model_decls(model, p, note or (lambda name: ""))
    src = _header(version, "frag")
    src += f"// diffenv export: the lecture's {model} fragment program ({'GLSL ES 3.00' if version == 'glsl300es' else 'GLSL 3.30'}).\n"
    src += "uniform vec3 eye;               // world-space eye position\nuniform samplerCube env;\n"
    src += _decls(version, decls)
    src += "in vec3 position;\nin vec3 normal;\nlayout(location = 0) out vec4 frag_color;\n\n"
    src += _OPTICS + "\n"
    if model == "glossy":
        src += _phong_glsl(lights) + "\n"
    if model in ("glass", "fresnel", "dispersion"):
        src += _refraction_fn(tir) + "\n"
    src += "void main() {\n"
    src += "    vec3 n = normalize(normal);\n    vec3 eye_to_point = normalize(position - eye);\n"
    src += "    // diffenv: a back face is a ray arriving from inside: the facing normal"
    src += " (and 1/eta).\n" if model in ("glass", "fresnel", "dispersion") else ".\n"
    src += "    bool inside = !gl_FrontFacing;\n    if (inside) n = -n;\n"
    if model in _FRAG_BODIES:
        return src + _FRAG_BODIES[model] + "}\n"
    rgb = np.asarray(p.eta).ndim == 1
    src += "    vec3 reflected = reflect(eye_to_point, n);\n    vec3 reflection = texture(env, reflected).rgb;\n"
    if not rgb:
        src += "    float eta = inside ? 1.0 / eta_ratio : eta_ratio;\n"
        src += "    vec3 refraction = refraction_lookup(eye_to_point, n, eta, reflection);\n"
    else:
        src += "    vec3 eta = inside ? 1.0 / eta_ratio : eta_ratio;\n"
        src += "    // Chromatic dispersion: channel c is channel c of the lookup along refract(I, N, eta[c]).\n"
        src += "    vec3 refraction = vec3(refraction_lookup(eye_to_point, n, eta.r, reflection).r,\n"
        src += "                           refraction_lookup(eye_to_point, n, eta.g, reflection).g,\n"
        src += "                           refraction_lookup(eye_to_point, n, eta.b, reflection).b);\n"
    if isinstance(p, Fresnel):
        src += "    float reflected_weight = fresnel_weight(eye_to_point, n, fresnel_bias, fresnel_scale, fresnel_power);\n"
        src += "    frag_color = vec4(reflected_weight * reflection + (1.0 - reflected_weight) * refraction, 1.0);\n"
    else:
        src += "    frag_color = vec4(refraction, 1.0);\n"
    return src + "}\n"


# ------------------------------------------------------------------------------------------------
# The ray-casting program (the viewer's): analytic shapes over a full-screen triangle
# ------------------------------------------------------------------------------------------------
def _orthonormal_basis(n):
    """diffenv.safemath.orthonormal_basis in numpy (Duff et al. 2017)."""
    x, y, z = (float(c) for c in n)
    sign = 1.0 if z >= 0 else -1.0
    a = -1.0 / (sign + z)
    b = x * y * a
    return np.array([1.0 + sign * x * x * a, sign * b, -sign * x]), np.array([b, sign + y * y * a, -y])


def _geometry_glsl(geometry) -> tuple[str, float]:
    """``bool hit_object(o, d, t_min, out t, out n)`` for the scene's object (the diffenv algorithm), and its scale."""
    sig = "bool hit_object(vec3 o, vec3 d, float t_min, out float t, out vec3 n)"
    if geometry is None or isinstance(geometry, Mesh):
        what = "no object" if geometry is None else "the mesh is rasterised in a separate pass"
        return f"// {what}\n{sig} {{\n    t = 0.0;\n    n = vec3(0.0, 0.0, 1.0);\n    return false;\n}}\n", 1.0
    if isinstance(geometry, Sphere):
        c, r = np.asarray(geometry.center, np.float64), float(geometry.radius)
        return (
            f"// diffenv.Sphere: perpendicular-distance discriminant, cancellation-free roots.\n"
            f"const vec3 SPHERE_CENTER = {_v3(c)};\nconst float SPHERE_RADIUS = {_f(r)};\n"
            f"{sig} {{\n"
            "    vec3 oc = o - SPHERE_CENTER;\n"
            "    float b = dot(oc, d);\n"
            "    vec3 perp = oc - b * d;\n"
            "    float r2 = SPHERE_RADIUS * SPHERE_RADIUS;\n"
            "    float disc = r2 - dot(perp, perp);\n"
            "    t = 0.0;\n    n = vec3(0.0, 0.0, 1.0);\n"
            "    if (!(disc >= 0.0)) return false;\n"
            "    float sq = sqrt(disc);\n"
            "    float c = dot(oc, oc) - r2;\n"
            "    float q = -b - (b >= 0.0 ? 1.0 : -1.0) * sq;\n"
            "    float ta = q != 0.0 ? c / q : 0.0;\n"
            "    float t0 = min(ta, q), t1 = max(ta, q);\n"
            "    if (!(t1 > t_min)) return false;\n"
            "    t = t0 > t_min ? t0 : t1;\n"
            "    n = (o + t * d - SPHERE_CENTER) / SPHERE_RADIUS;\n"
            "    return true;\n}\n",
            r,
        )
    if isinstance(geometry, Plane):
        pt, nr = np.asarray(geometry.point, np.float64), np.asarray(geometry.normal, np.float64)
        u, v = _orthonormal_basis(nr)
        ext = geometry.extent
        clip = (
            "    vec3 rel = o + t * d - PLANE_POINT;\n"
            f"    if (abs(dot(rel, PLANE_U)) > {_f(ext)} || abs(dot(rel, PLANE_V)) > {_f(ext)}) return false;\n"
            if math.isfinite(ext)
            else ""
        )
        return (
            f"// diffenv.Plane (two-sided; the back side is 'inside').\n"
            f"const vec3 PLANE_POINT = {_v3(pt)};\nconst vec3 PLANE_NORMAL = {_v3(nr)};\n"
            f"const vec3 PLANE_U = {_v3(u)};\nconst vec3 PLANE_V = {_v3(v)};\n"
            f"{sig} {{\n"
            "    float denom = dot(d, PLANE_NORMAL);\n"
            "    t = denom != 0.0 ? dot(PLANE_POINT - o, PLANE_NORMAL) / denom : 0.0;\n"
            "    n = PLANE_NORMAL;\n"
            "    if (!(denom != 0.0 && t > t_min)) return false;\n"
            f"{clip}"
            "    return true;\n}\n",
            float(ext) if math.isfinite(ext) else 1.0,
        )
    if isinstance(geometry, Torus):
        c = np.asarray(geometry.center, np.float64)
        a = np.asarray(geometry.axis, np.float64)
        u, v = _orthonormal_basis(a)
        R, r = float(geometry.major), float(geometry.minor)
        return (
            "// diffenv.Torus: the quartic in the ray parameter, split into monotone pieces at the roots of\n"
            "// its derivative (those of the cubic found the same way), bisected, the first root kept, then\n"
            "// one Newton step on the signed distance. float32: 28 bisection steps, as diffenv uses.\n"
            f"const vec3 TORUS_CENTER = {_v3(c)};\nconst vec3 TORUS_AXIS = {_v3(a)};\n"
            f"const vec3 TORUS_U = {_v3(u)};\nconst vec3 TORUS_V = {_v3(v)};\n"
            f"const float TORUS_MAJOR = {_f(R)};\nconst float TORUS_MINOR = {_f(r)};\n"
            "vec3 torus_local(vec3 x) { return vec3(dot(x, TORUS_U), dot(x, TORUS_V), dot(x, TORUS_AXIS)); }\n"
            "float torus_sdf(vec3 p) {\n"
            "    vec3 q = torus_local(p - TORUS_CENTER);\n"
            "    float rho = sqrt(q.x * q.x + q.y * q.y);\n"
            "    return sqrt((rho - TORUS_MAJOR) * (rho - TORUS_MAJOR) + q.z * q.z) - TORUS_MINOR;\n"
            "}\n"
            "vec3 safe_normalize(vec3 x) { float l = length(x); return l > 0.0 ? x / l : vec3(0.0); }\n"
            "vec3 torus_normal(vec3 p) {\n"
            "    vec3 rel = p - TORUS_CENTER;\n"
            "    vec3 radial = safe_normalize(rel - dot(rel, TORUS_AXIS) * TORUS_AXIS);\n"
            "    return safe_normalize(rel - TORUS_MAJOR * radial);\n"
            "}\n"
            "// Polynomial a0 t^4 + a.x t^3 + a.y t^2 + a.z t + a.w (quartic) or a0 t^3 + a.x t^2 + a.y t + a.z (cubic).\n"
            "float poly(float a0, vec4 a, bool quartic, float t) {\n"
            "    float v = ((a0 * t + a.x) * t + a.y) * t + a.z;\n"
            "    return quartic ? v * t + a.w : v;\n"
            "}\n"
            "float bisect(float a0, vec4 a, bool quartic, float lo, float hi, out bool has) {\n"
            "    float flo = poly(a0, a, quartic, lo), fhi = poly(a0, a, quartic, hi);\n"
            "    has = (flo <= 0.0) != (fhi <= 0.0);\n"
            "    bool rising = fhi > flo;\n"
            "    for (int i = 0; i < 28; ++i) {\n"
            "        float mid = 0.5 * (lo + hi);\n"
            "        bool right = (poly(a0, a, quartic, mid) <= 0.0) == rising;\n"
            "        if (right) lo = mid; else hi = mid;\n"
            "    }\n"
            "    return 0.5 * (lo + hi);\n"
            "}\n"
            f"{sig} {{\n"
            "    float L = TORUS_MAJOR + TORUS_MINOR;\n"
            "    float R = TORUS_MAJOR / L, r = TORUS_MINOR / L;\n"
            "    vec3 ol = torus_local(o - TORUS_CENTER) / L;\n"
            "    vec3 dl = torus_local(d);\n"
            "    float tmin = t_min / L;\n"
            "    t = 0.0;\n    n = vec3(0.0, 0.0, 1.0);\n"
            "    float b = dot(ol, dl);\n"
            "    vec3 perp = ol - b * dl;\n"
            "    float disc = (1.0 + 1e-3) * (1.0 + 1e-3) - dot(perp, perp);\n"
            "    float sq = sqrt(max(disc, 0.0));\n"
            "    float ta = max(-b - sq, tmin), tb = -b + sq;\n"
            "    if (!(disc > 0.0 && tb > ta)) return false;\n"
            "    float span = tb - ta;\n"
            "    vec3 p0 = ol + ta * dl;\n"
            "    float m = dot(p0, p0), nn = dot(p0, dl);\n"
            "    float k = m + R * R - r * r;\n"
            "    float dxy = dl.x * dl.x + dl.y * dl.y;\n"
            "    float pdxy = p0.x * dl.x + p0.y * dl.y;\n"
            "    float pxy = p0.x * p0.x + p0.y * p0.y;\n"
            "    vec4 c4 = vec4(4.0 * nn, 4.0 * nn * nn + 2.0 * k - 4.0 * R * R * dxy,\n"
            "                   4.0 * nn * k - 8.0 * R * R * pdxy, k * k - 4.0 * R * R * pxy);\n"
            "    vec4 c3 = vec4(3.0 * c4.x, 2.0 * c4.y, c4.z, 0.0);\n"
            "    float qd = 36.0 * c4.x * c4.x - 96.0 * c4.y;\n"
            "    float qs = sqrt(max(qd, 0.0));\n"
            "    float q1 = clamp((-6.0 * c4.x - qs) / 24.0, 0.0, span);\n"
            "    float q2 = clamp((-6.0 * c4.x + qs) / 24.0, 0.0, span);\n"
            "    float cb[4] = float[4](0.0, q1, q2, span);\n"
            "    float qb[5];\n"
            "    qb[0] = 0.0;\n    qb[4] = span;\n"
            "    for (int i = 0; i < 3; ++i) {\n"
            "        bool has;\n"
            "        float root = bisect(4.0, c3, false, cb[i], cb[i + 1], has);\n"
            "        qb[i + 1] = has ? root : cb[i + 1];\n"
            "    }\n"
            "    bool found = false;\n"
            "    float th = 0.0;\n"
            "    for (int i = 0; i < 4; ++i) {\n"
            "        bool has;\n"
            "        float root = bisect(1.0, c4, true, qb[i], qb[i + 1], has);\n"
            "        if (has && !found) { th = root; found = true; }\n"
            "    }\n"
            "    if (!found) return false;\n"
            "    float t0 = (th + ta) * L;\n"
            "    vec3 p = o + t0 * d;\n"
            "    float dFdt = dot(torus_normal(p), d);\n"
            "    t = t0 - (dFdt != 0.0 ? torus_sdf(p) / dFdt : 0.0);\n"
            "    n = torus_normal(o + t * d);\n"
            "    return true;\n}\n",
            R + r,
        )
    raise InputError(f"the viewer cannot show a {type(geometry).__name__}", field="geometry")


def _raycast_decls(scene, params_by_model, model):
    """The ray-casting program's material and option declarations (one set for all models)."""
    p = params_by_model
    eta_of = params_by_model.get(model) if model in ("glass", "fresnel", "dispersion") else p["fresnel"]
    eta = np.asarray(eta_of.eta, dtype=np.float64)
    fr = p[model] if model in ("fresnel", "dispersion") else p["fresnel"]
    gl = p["glossy"]
    return [
        ("int", "model", _MODEL_CODE[model], "0 skybox, 1 mirror, 2 glass, 3 fresnel, 4 dispersion, 5 glossy"),
        ("vec3", "eta_ratio", np.broadcast_to(eta, (3,)), "n_incident / n_transmitted (per channel if eta_rgb)"),
        ("bool", "eta_rgb", eta.ndim == 1, "one refraction per channel (dispersion)"),
        ("float", "fresnel_bias", float(fr.bias), ""),
        ("float", "fresnel_scale", float(fr.scale), ""),
        ("float", "fresnel_power", float(fr.power), ""),
        ("float", "glossy_weight", float(gl.w), "glossy: mirror weight w"),
        ("vec3", "ambient", np.asarray(gl.ambient), ""),
        ("vec3", "diffuse", np.asarray(gl.diffuse), ""),
        ("vec3", "specular", np.asarray(gl.specular), ""),
        ("float", "shininess", float(gl.shininess), ""),
        ("int", "interfaces", int(scene.interfaces), "1: the lecture's single refraction; 2: enter and leave"),
        ("bool", "tir_black", scene.tir == "black", 'TIR policy: false = "reflect" (default), true = "black"'),
        ("bool", "exit_fresnel", scene.exit == "fresnel", 'interfaces=2: weight the exit by 1 - w (exit="fresnel")'),
    ]


_SHADE = """\
// ---- diffenv.shading.shade, for one surface point ----
// Rays leaving a closed object (interfaces = 2; diffenv.shading.trace_through): the ray inside
// meets the surface, refracts out with 1/eta, or reflects internally (TIR) up to MAX_BOUNCES times.
vec3 through(vec3 origin, vec3 dir, float eta, out float weight) {
    float t_min = REL_EPS * OBJECT_SCALE;
    float inv_eta = eta != 0.0 ? 1.0 / eta : 1.0;
    weight = 1.0;
    vec3 pos = origin, cur = dir;
    for (int i = 0; i <= MAX_BOUNCES; ++i) {
        float t;
        vec3 nrm;
        if (!hit_object(pos, cur, t_min, t, nrm)) return cur;  // no exit found: leaves unbent
        vec3 N = -nrm;                                         // the facing (inward) normal
        if (refract_k(cur, N, inv_eta) >= 0.0) {
            if (exit_fresnel && (model == 3 || model == 4))
                weight *= 1.0 - fresnel_weight(cur, N, fresnel_bias, fresnel_scale, fresnel_power);
            return normalize(refract(cur, N, inv_eta));
        }
        pos = pos + t * cur;
        cur = reflect(cur, N);
    }
    if (tir_black) weight = 0.0;  // still trapped
    return cur;
}

// Refracted colour for one eta (n_incident / n_transmitted on this side); TIR takes `fallback`
// (the reflection) or black, by the TIR policy.
vec3 refraction_lookup(vec3 I, vec3 N, vec3 P, float eta, vec3 fallback) {
    if (refract_k(I, N, eta) < 0.0) return tir_black ? vec3(0.0) : fallback;
    vec3 T = refract(I, N, eta);
    if (interfaces == 2) {
        float w;
        vec3 out_dir = through(P, normalize(T), eta, w);
        return texture(env, out_dir).rgb * w;
    }
    return texture(env, T).rgb;
}

// I: unit ray direction; n_out: the outward normal; inside: the ray arrives from inside.
vec3 shade(vec3 I, vec3 n_out, bool inside, vec3 P) {
    vec3 N = inside ? -n_out : n_out;
    vec3 A = texture(env, reflect(I, N)).rgb;
    if (model == 1) return A;
    if (model == 5) return glossy_weight * A + (1.0 - glossy_weight) * phong(P, N, -I, ambient, diffuse, specular, shininess);
    vec3 eta = inside ? 1.0 / eta_ratio : eta_ratio;
    vec3 refr;
    if (eta_rgb) {
        refr = vec3(refraction_lookup(I, N, P, eta.r, A).r,
                    refraction_lookup(I, N, P, eta.g, A).g,
                    refraction_lookup(I, N, P, eta.b, A).b);
    } else {
        refr = refraction_lookup(I, N, P, eta.x, A);
    }
    if (model == 2) return refr;
    float w = fresnel_weight(I, N, fresnel_bias, fresnel_scale, fresnel_power);
    return w * A + (1.0 - w) * refr;
}
"""

_RAYCAST_VERT = """\
// diffenv export: a full-screen triangle for the ray-casting fragment program
// (glDrawArrays(GL_TRIANGLES, 0, 3) with no attributes; desktop core GL needs a bound VAO).
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    gl_Position = vec4(2.0 * p - 1.0, 0.0, 1.0);
}
"""


def raycast_program(scene, params=None, *, version: str = "glsl300es", alternatives=None, uniforms: bool = False) -> tuple[str, str]:
    """The viewer's ray-casting programs ``(vertex, fragment)`` for the scene's analytic object.

    The fragment program casts one ray per pixel through its centre with diffenv's camera model
    (``gl_FragCoord`` is the pixel centre; row 0 of diffenv's image is the top, i.e. the highest
    ``gl_FragCoord.y``): ``d = normalize(x*cam_right + y*cam_up - cam_back)``, ``x = (2*px/W -
    1)*tan(fov_y/2)*W/H``, ``y = (2*py/H - 1)*tan(fov_y/2)``. It intersects the object with
    diffenv's algorithm, shades hits with the material (uniform ``model`` switches it) and shows
    the environment along missed rays. The camera and the material are written in as defaults
    (``uniforms=True``: plain uniforms in ES 3.00, as the viewer sets them).
    """
    cam = scene.camera
    basis = np.asarray(cam.basis, np.float64)
    geo_src, obj_scale = _geometry_glsl(scene.geometry)
    pbm = viewer_params(scene.model, params, alternatives)
    decls = _raycast_decls(scene, pbm, scene.model)
    cam_decls = [
        ("vec3", "cam_eye", np.asarray(cam.eye), "eye position"),
        ("vec3", "cam_right", basis[0], "camera basis (gluLookAt): right"),
        ("vec3", "cam_up", basis[1], "up"),
        ("vec3", "cam_back", basis[2], "backward (the camera looks along -cam_back)"),
        ("float", "tan_half_fov", math.tan(math.radians(cam.fov_y) / 2), f"tan(fov_y / 2), fov_y = {cam.fov_y:g} degrees"),
    ]
    frag = _header(version, "frag")
    frag += f"// diffenv export: ray casting of the scene's object ({'GLSL ES 3.00' if version == 'glsl300es' else 'GLSL 3.30'}).\n"
    frag += "uniform samplerCube env;\nuniform vec2 resolution;        // viewport size in pixels (W, H)\n"
    frag += "uniform bool show_object;        // false: the environment only (the background pass for meshes)\n"
    frag += _decls(version, cam_decls, uniforms=uniforms)
    frag += _decls(version, decls, uniforms=uniforms)
    frag += f"#define MAX_BOUNCES {int(scene.max_bounces)}\n#define REL_EPS {_f(REL_EPS)}\n#define OBJECT_SCALE {_f(obj_scale)}\n"
    frag += "layout(location = 0) out vec4 frag_color;\n\n"
    frag += _OPTICS + "\n" + _phong_glsl(scene.lights) + "\n" + geo_src + "\n" + _SHADE + "\n"
    frag += """\
// The ray through this pixel's centre (diffenv.Camera.rays with spp = 1).
vec3 camera_ray() {
    float aspect = resolution.x / resolution.y;
    float x = (2.0 * gl_FragCoord.x / resolution.x - 1.0) * tan_half_fov * aspect;
    float y = (2.0 * gl_FragCoord.y / resolution.y - 1.0) * tan_half_fov;
    return normalize(x * cam_right + y * cam_up - cam_back);
}

void main() {
    vec3 d = camera_ray();
    float t;
    vec3 n;
    vec3 color;
    if (show_object && model != 0 && hit_object(cam_eye, d, 0.0, t, n)) {
        color = shade(d, n, dot(d, n) > 0.0, cam_eye + t * d);
    } else {
        color = texture(env, d).rgb;  // misses show the environment
    }
    frag_color = vec4(color, 1.0);
}
"""
    return _header(version, "vert") + _RAYCAST_VERT, frag


# The viewer's mesh pass. Rasterisation only decides which triangle covers a pixel: the fragment
# program intersects the pixel's own ray (the ray caster's camera_ray) with that triangle, as
# diffenv.Mesh does (Moller-Trumbore, barycentric vertex normals, the smooth-normal flip rule,
# inside from the geometric normal), so rasteriser sub-pixel snapping does not move the shading.
# Every vertex carries its triangle's three corners and normals as flat attributes.
_MESH_VERT = """\
uniform mat4 view_projection;
layout(location = 0) in vec3 vertex_position;
layout(location = 1) in vec3 corner0;
layout(location = 2) in vec3 corner1;
layout(location = 3) in vec3 corner2;
layout(location = 4) in vec3 corner_normal0;
layout(location = 5) in vec3 corner_normal1;
layout(location = 6) in vec3 corner_normal2;
flat out vec3 v0, v1, v2, n0, n1, n2;
void main() {
    v0 = corner0; v1 = corner1; v2 = corner2;
    n0 = corner_normal0; n1 = corner_normal1; n2 = corner_normal2;
    gl_Position = view_projection * vec4(vertex_position, 1.0);
}
"""

_MESH_FRAG_MAIN = """\
flat in vec3 v0, v1, v2, n0, n1, n2;
vec3 safe_normalize3(vec3 x) { float l = length(x); return l > 0.0 ? x / l : vec3(0.0); }
void main() {
    vec3 d = camera_ray();
    vec3 e1 = v1 - v0, e2 = v2 - v0;
    vec3 p = cross(d, e2);
    float det = dot(e1, p);
    float inv = det != 0.0 ? 1.0 / det : 0.0;
    vec3 s = cam_eye - v0;
    float u = dot(s, p) * inv;
    vec3 q = cross(s, e1);
    float v = dot(d, q) * inv;
    float t = dot(e2, q) * inv;
    vec3 geo = safe_normalize3(cross(e1, e2));
    vec3 n = safe_normalize3((1.0 - u - v) * n0 + u * n1 + v * n2);
    if (dot(n, geo) < 0.0) n = geo;  // keep the shading normal on the geometric side
    frag_color = vec4(shade(d, n, dot(d, geo) > 0.0, cam_eye + t * d), 1.0);
}
"""


def _mesh_programs(scene, params, alternatives):
    _, frag = raycast_program(scene, params, alternatives=alternatives, uniforms=True)
    head, _, _ = frag.partition("void main() {")
    return _header("glsl300es", "vert") + _MESH_VERT, head + _MESH_FRAG_MAIN


# ------------------------------------------------------------------------------------------------
# Cube-map faces as 8-bit PNG
# ------------------------------------------------------------------------------------------------
def face_pngs(cubemap) -> list[bytes]:
    """The six faces as 8-bit RGB PNG files (``round(clip(v, 0, 1) * 255)``), top row first, no flips."""
    import imageio.v3 as iio

    faces = np.asarray(cubemap.faces, dtype=np.float64)
    q = np.round(np.clip(faces, 0.0, 1.0) * 255.0).astype(np.uint8)
    return [iio.imwrite("<bytes>", q[i], extension=".png") for i in range(6)]


def _data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


# ------------------------------------------------------------------------------------------------
# export_glsl: all files of `diffenv export-glsl`
# ------------------------------------------------------------------------------------------------
def export_glsl(
    scene, params=None, *, stderr: dict | None = None, source: str | None = None, fitted: bool = True, envmap: bool = True
) -> dict[str, str | bytes]:
    """The files of ``diffenv export-glsl`` as ``{relative path: text or bytes}`` (nothing is written).

    For each GLSL version (``glsl300es/``, ``glsl330/``): ``environment.vert`` (the lecture's
    vertex program), ``mirror.frag``, ``glass.frag``, ``fresnel.frag``, ``dispersion.frag``,
    ``glossy.frag`` (the lecture's fragment programs, with ``params`` written in for the scene's
    model and values derived from them for the others, see :func:`viewer_params`) and
    ``raycast.vert``/``raycast.frag`` (the viewer's ray caster for an analytic object; absent for
    meshes). Also ``params.json`` (the values), ``README.md`` and, with ``envmap=True``, the
    cube-map faces as ``envmap/posx.png`` ... (8-bit, as the viewer uploads them).
    """
    model = scene.model
    word = "fitted" if fitted else "scene"
    pbm = viewer_params(model, params)
    files: dict[str, str | bytes] = {}
    analytic = not isinstance(scene.geometry, Mesh)
    for ver in VERSIONS:
        files[f"{ver}/environment.vert"] = vertex_program(ver)
        for m in ("mirror", "glass", "fresnel", "dispersion", "glossy"):
            note = _noter(m, model, None, word, stderr)
            files[f"{ver}/{m}.frag"] = fragment_program(m, pbm[m], version=ver, lights=scene.lights, tir=scene.tir, note=note)
        if analytic:
            v, f = raycast_program(scene, params, version=ver)
            files[f"{ver}/raycast.vert"], files[f"{ver}/raycast.frag"] = v, f
    files["params.json"] = (
        json.dumps(
            {
                "model": model,
                "params": params_to_dict(pbm[model]),
                "stderr": stderr,
                "source": source,
                "models": {m: params_to_dict(p) for m, p in pbm.items() if m != "skybox"},
                "uniforms": {m: {n: np.asarray(v).tolist() for _, n, v, _ in _model_decls(m, pbm[m])} for m in pbm if m != "skybox"},
            },
            indent=2,
        )
        + "\n"
    )
    if envmap:
        from .cubemap import FACE_NAMES

        for name, png in zip(FACE_NAMES, face_pngs(scene.envmap), strict=True):
            files[f"envmap/{name}.png"] = png
    files["README.md"] = _readme(scene, pbm[model], stderr, source, word, analytic, envmap)
    return files


def _readme(scene, p, stderr, source, word, analytic, envmap) -> str:
    model = scene.model
    vals = "\n".join(
        f"| `{k}` | {json.dumps(v)} | {_fmt_stderr(stderr, k).replace(' +- ', '') or '-'} |" for k, v in params_to_dict(p).items()
    )
    rc = (
        "- `raycast.vert` + `raycast.frag`: the program of `diffenv view` for this scene's analytic object, which\n"
        '  matches `diffenv render` (with `edges="seamless"`) to 1/255: draw one triangle\n'
        "  (`glDrawArrays(GL_TRIANGLES, 0, 3)`, no attributes) and set `env` and `resolution` (the viewport\n"
        "  size); the camera (`cam_*`, `tan_half_fov`) and the material are written in. `model` switches the\n"
        "  model (0 skybox, 1 mirror, 2 glass, 3 fresnel, 4 dispersion, 5 glossy); `show_object = false` draws\n"
        "  only the environment (a background pass under a mesh).\n"
        if analytic
        else ""
    )
    return f"""# GLSL programs exported by diffenv

Source: `{source or "(a Scene object)"}`; model **{model}**. The {word} values (written into the
programs; also in `params.json`):

| parameter | value | standard error |
|---|---|---|
{vals if vals else "| (none) | | |"}

## Files

`glsl300es/` is GLSL ES 3.00 (WebGL2, OpenGL ES 3), `glsl330/` is GLSL 3.30 core (desktop OpenGL);
the programs are the same otherwise.

- `environment.vert`: the lecture's vertex program. It passes the world-space `position` and
  `normal` on; set `model_matrix` (object to world), `normal_matrix` (the inverse transpose of its
  3x3 part) and `view_projection` (projection * view, the view from gluLookAt). Attributes: location
  0 `vertex_position`, location 1 `vertex_normal`.
- `mirror.frag`, `glass.frag`, `fresnel.frag`, `dispersion.frag`, `glossy.frag`: the lecture's fragment
  programs (`reflect`, `refract` with `eta_ratio`, the Fresnel weight
  `clamp(fresnel_bias + fresnel_scale * pow(1 + dot(N, I), fresnel_power), 0, 1)`, one `eta_ratio`
  per RGB channel, `glossy_weight * mirror + (1 - glossy_weight) * phong`). Set `eye` (the world-space
  eye position) and `env` (the cube-map sampler). The {model} program holds the {word} values; the
  others hold the values they share with it, else diffenv's defaults. Beyond the lecture they
  follow diffenv: a back face (a ray from inside) uses the flipped normal and `1/eta_ratio`, and
  total internal reflection takes {"the reflected colour" if scene.tir == "reflect" else "black"} (the lecture's shader samples `vec3(0)`).
{rc}
In `glsl330/` the values are uniform initializers (`uniform float eta_ratio = ...;`), so
`glUniform*` can still change them. GLSL ES forbids uniform initializers, so in `glsl300es/` they
are constants; insert `#define DIFFENV_UNIFORMS` after the `#version` line to get plain uniforms
(then set them from `params.json`).

## The cube map (how diffenv's conventions map onto OpenGL)

{"`envmap/posx.png` ... `negz.png` are the faces as 8-bit PNG. " if envmap else ""}Upload face i (0 +X, 1 -X, 2 +Y, 3 -Y,
4 +Z, 5 -Z) to `GL_TEXTURE_CUBE_MAP_POSITIVE_X + i` **as loaded, top row first, with no flips**
(in WebGL: `gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false)`; with stb_image:
`stbi_set_flip_vertically_on_load(0)`), filter `GL_LINEAR`, wrap `GL_CLAMP_TO_EDGE`. For diffenv's
`edges="seamless"` (what WebGL2 always does) call `glEnable(GL_TEXTURE_CUBE_MAP_SEAMLESS)` on desktop
GL; without it desktop GL filters each face on its own, which is diffenv's `edges="clamp"` (the
lecture's GL_CLAMP). This scene uses filter `{scene.filter}`, edges `{scene.edges}`.
Values are used as stored (no sRGB decoding): use `GL_RGBA8`, not `GL_SRGB8_ALPHA8`, and write to a
non-sRGB framebuffer.
"""


# ------------------------------------------------------------------------------------------------
# The viewer page
# ------------------------------------------------------------------------------------------------
def _slider_ranges(pbm):
    """Slider ranges ``{name: [lo, hi, step]}`` that cover the values in ``pbm``."""
    rng = {"eta": [0.3, 1.5, 0.001], "bias": [-1.0, 1.0, 0.001], "scale": [0.0, 2.0, 0.001], "power": [0.0, 10.0, 0.01],
           "w": [0.0, 1.0, 0.001], "ambient": [0.0, 1.0, 0.001], "diffuse": [0.0, 1.0, 0.001], "specular": [0.0, 1.0, 0.001],
           "shininess": [1.0, 256.0, 0.5]}  # fmt: skip
    for p in pbm.values():
        for k, v in params_to_dict(p).items():
            a = np.asarray(v, dtype=np.float64)
            lo, hi, st = rng[k]
            rng[k] = [min(lo, float(a.min())), max(hi, float(a.max())), st]
    return rng


def viewer_html(
    scene,
    params=None,
    *,
    stderr: dict | None = None,
    alternatives: dict | None = None,
    snapshot=None,
    width: int | None = None,
    height: int | None = None,
    flip_face: int | None = None,
    title: str | None = None,
    source: str | None = None,
    check_programs: dict | None = None,
) -> str:
    """One self-contained HTML page (WebGL2) showing the scene's object with the material in its environment.

    Interactive: drag to orbit (around the point of the view axis nearest the object), wheel to
    zoom, a model switch (mirror / glass / fresnel / dispersion / glossy / skybox), sliders for
    the parameters, the TIR policy and (closed analytic objects) one or two interfaces. The cube
    map is embedded as six base64 PNG data URLs and uploaded top row first with no flips
    (``UNPACK_FLIP_Y_WEBGL = false``) to ``TEXTURE_CUBE_MAP_POSITIVE_X + i``, ``LINEAR`` (the
    scene's filter) and ``CLAMP_TO_EDGE``. Spheres, tori and planes are ray-cast with the
    diffenv algorithms (:func:`raycast_program`); meshes are rasterised with smooth normals
    (interpolated vertex normals, diffenv's flip rule) and one interface.

    Args:
        scene: a :class:`diffenv.Scene` (camera, object, environment, model, options).
        params: the material of ``scene.model`` (a pytree or dict; defaults where ``None``).
        stderr: standard errors by parameter name, shown next to the values.
        alternatives: ``{model: params}`` for the other models of the switch (see :func:`viewer_params`).
        snapshot: ``None`` for the interactive page, or a list of models (``True``: the scene's
            model): the page renders each at the scene camera into a ``width x height`` canvas
            and writes ``canvas.toDataURL()`` of each, as JSON, into ``<pre id="diffenv-result">``.
        width, height: the snapshot canvas size (default: the camera's).
        flip_face: a test control: upload this face with ``UNPACK_FLIP_Y_WEBGL = true`` (wrong).
        title: the page title.
        source: the file the scene came from (shown in the page).
        check_programs: ``{name: (vertex, fragment)}`` GLSL ES 3.00 programs to compile and link
            in the page; their status and logs go into the result JSON (``"programs"``).
    """
    if scene.interfaces == 2 and isinstance(scene.geometry, Mesh) and scene.model in ("glass", "fresnel", "dispersion"):
        raise InputError(
            "the viewer rasterises meshes with one interface only (interfaces=2 needs a sphere or torus); use --interfaces 1",
            field="render.interfaces",
        )
    model = scene.model
    pbm = viewer_params(model, params, alternatives)
    cam = scene.camera
    W, H = int(width or cam.width), int(height or cam.height)
    if snapshot is True:
        snapshot = [model]
    if snapshot is not None:
        bad = [m for m in snapshot if m not in VIEWER_MODELS]
        if bad:
            raise InputError(f"unknown model(s) {bad}; expected some of {list(VIEWER_MODELS)}", field="snapshot")
    if flip_face is not None and flip_face not in range(6):
        raise InputError(f"must be a face index 0..5, got {flip_face!r}", field="flip_face")
    vert, frag = raycast_program(scene, params, alternatives=alternatives, uniforms=True)
    mesh = None
    if isinstance(scene.geometry, Mesh):
        mv, mf = _mesh_programs(scene, params, alternatives)
        g = scene.geometry
        v = np.asarray(g.vertices, np.float64)
        f = np.asarray(g.faces, np.int64)
        vn = np.asarray(g.vertex_normals, np.float64)
        tri = v[f]  # (F, 3 corners, 3)
        geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        geo /= np.maximum(np.linalg.norm(geo, axis=-1, keepdims=True), 1e-300)
        nrm = vn[f] if g.smooth else np.repeat(geo[:, None], 3, axis=1)
        # Per vertex: its position, then the triangle's three corners and three normals (flat).
        flat = np.concatenate([tri.reshape(-1, 9), nrm.reshape(-1, 9)], axis=-1)  # (F, 18)
        inter = np.concatenate([tri, np.repeat(flat[:, None], 3, axis=1)], axis=-1).astype(np.float32)  # (F, 3, 21)
        lo, hi = v.min(axis=0), v.max(axis=0)
        mesh = {
            "vert": mv,
            "frag": mf,
            "data": base64.b64encode(inter.tobytes()).decode("ascii"),
            "count": int(3 * len(f)),
            "center": ((lo + hi) / 2).tolist(),
            "radius": float(np.linalg.norm(hi - lo) / 2),
        }
    g = scene.geometry
    if isinstance(g, Sphere):
        center, radius = np.asarray(g.center).tolist(), float(g.radius)
    elif isinstance(g, Torus):
        center, radius = np.asarray(g.center).tolist(), float(g.major + g.minor)
    elif isinstance(g, Plane):
        center, radius = np.asarray(g.point).tolist(), float(g.extent) if math.isfinite(g.extent) else 1.0
    elif mesh is not None:
        center, radius = mesh["center"], mesh["radius"]
    else:
        center, radius = None, 1.0
    filt = {"nearest": "NEAREST", "bilinear": "LINEAR", "trilinear": "LINEAR_MIPMAP_LINEAR"}[scene.filter]
    models_cfg = {}
    for m, p in pbm.items():
        models_cfg[m] = params_to_dict(p)
    cfg = {
        "model": model,
        "models": models_cfg,
        "fitted": params_to_dict(pbm[model]),
        "stderr": stderr or {},
        "ranges": _slider_ranges(pbm),
        "camera": {
            "eye": np.asarray(cam.eye, np.float64).tolist(),
            "basis": np.asarray(cam.basis, np.float64).tolist(),
            "tan_half_fov": math.tan(math.radians(cam.fov_y) / 2),
            "fov_y": cam.fov_y,
        },  # fmt: skip
        "object": {
            "center": center,
            "radius": radius,
            "closed": bool(getattr(g, "closed", False)) and mesh is None,
            "kind": type(g).__name__ if g is not None else "none",
        },  # fmt: skip
        "interfaces": int(scene.interfaces),
        "tir": scene.tir,
        "exit": scene.exit,
        "filter": filt,
        "edges": scene.edges,
        "snapshot": snapshot,
        "size": [W, H],
        "flip_face": -1 if flip_face is None else int(flip_face),
        "source": source or "",
        "programs": {"raycast": [vert, frag]},
        "mesh": mesh,
        "check": {k: list(v) for k, v in (check_programs or {}).items()},
        "codes": _MODEL_CODE,
    }
    t = title or f"diffenv viewer: {model}"
    # The faces are <img> elements: images in the document hold the load event back until they
    # are decoded, and the page does all its work synchronously in the load handler, so the
    # result is in the DOM when headless Chromium dumps it (no race with asynchronous decoding).
    faces = "\n".join(f'<img id="face{i}" alt="face {i}" src="{_data_url(b)}">' for i, b in enumerate(face_pngs(scene.envmap)))
    page = _PAGE.replace("@@TITLE@@", _html.escape(t)).replace("@@FACES@@", faces)
    return page.replace("@@CONFIG@@", json.dumps(cfg).replace("</", "<\\/"))


def compile_check_html(programs: dict) -> str:
    """A page that compiles and links GLSL ES 3.00 programs ``{name: (vertex, fragment)}`` in WebGL2.

    The result (``{"programs": {name: {"ok", "log"}}}``) goes into ``<pre id="diffenv-result">``.
    """
    cfg = {"check": {k: list(v) for k, v in programs.items()}}
    return _CHECK_PAGE.replace("@@CONFIG@@", json.dumps(cfg).replace("</", "<\\/"))


_CHECK_JS = r"""
function checkPrograms(gl, progs) {
  const out = {};
  for (const name of Object.keys(progs)) {
    const [vs, fs] = progs[name];
    const log = [];
    const sh = [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]].map(([type, src]) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      const stage = type === gl.VERTEX_SHADER ? 'vertex: ' : 'fragment: ';
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) log.push(stage + gl.getShaderInfoLog(s));
      return s;
    });
    let ok = log.length === 0;
    if (ok) {
      const p = gl.createProgram();
      gl.attachShader(p, sh[0]); gl.attachShader(p, sh[1]);
      gl.linkProgram(p);
      if (!gl.getProgramParameter(p, gl.LINK_STATUS)) { ok = false; log.push('link: ' + gl.getProgramInfoLog(p)); }
    }
    out[name] = {ok: ok, log: log.join('\n')};
  }
  return out;
}
function report(obj) {
  const el = document.getElementById('diffenv-result');
  el.textContent = JSON.stringify(obj);
  document.title = 'diffenv:' + (obj.status || 'done');
}
"""

_CHECK_PAGE = (
    """<!doctype html>
<html><head><meta charset="utf-8"><title>diffenv: GLSL compile check</title></head>
<body><canvas id="c" width="4" height="4"></canvas><pre id="diffenv-result">pending</pre>
<script>
const CFG = @@CONFIG@@;
"""
    + _CHECK_JS
    + """
try {
  const gl = document.getElementById('c').getContext('webgl2');
  if (!gl) report({status: 'error', error: 'WebGL2 is not available'});
  else report({status: 'ok', renderer: gl.getParameter(gl.RENDERER), programs: checkPrograms(gl, CFG.check)});
} catch (e) { report({status: 'error', error: String(e)}); }
</script></body></html>
"""
)

_PAGE = (
    r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>@@TITLE@@</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
  html, body { margin: 0; height: 100%; background: #111; color: #ddd; font: 13px/1.35 system-ui, sans-serif; overflow: hidden; }
  #c { position: absolute; left: 0; top: 0; width: 100%; height: 100%; display: block; cursor: grab; touch-action: none; }
  body.snapshot #c { width: auto; height: auto; }
  #panel { position: absolute; right: 10px; top: 10px; width: 270px; background: rgba(20,20,24,0.86); border: 1px solid #333;
           border-radius: 6px; padding: 10px 12px; max-height: calc(100% - 40px); overflow-y: auto; }
  body.snapshot #panel, body.snapshot #help { display: none; }
  #panel h1 { font-size: 14px; margin: 0 0 6px; }
  #panel .src { color: #999; font-size: 11px; word-break: break-all; margin-bottom: 8px; }
  #panel label { display: block; margin-top: 6px; }
  #panel .row { display: flex; align-items: center; gap: 6px; }
  #panel .row input[type=range] { flex: 1; }
  #panel .row span { width: 52px; text-align: right; font-variant-numeric: tabular-nums; }
  #panel .fit { color: #8ab; font-size: 11px; }
  #panel select, #panel button { font: inherit; }
  #help { position: absolute; left: 10px; bottom: 8px; color: #aaa; font-size: 12px; text-shadow: 0 0 3px #000; }
  #diffenv-result { display: none; }
  #err { position: absolute; left: 10px; top: 10px; color: #f88; white-space: pre-wrap; }
</style></head>
<body>
<canvas id="c"></canvas>
<div id="panel"></div>
<div id="help">drag: orbit &middot; wheel: zoom &middot; double-click or R: reset view</div>
<pre id="err"></pre>
<pre id="diffenv-result">pending</pre>
<div id="faces" hidden>
@@FACES@@
</div>
<script>
"use strict";
const CFG = @@CONFIG@@;
"""
    + _CHECK_JS
    + r"""
const canvas = document.getElementById('c');
if (CFG.snapshot) document.body.classList.add('snapshot');

// ---- small vector helpers (double precision in JS) ----
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const norm = a => Math.sqrt(dot(a, a));
function rotate(v, axis, ang) {  // Rodrigues, unit axis
  const c = Math.cos(ang), s = Math.sin(ang), k = axis;
  const kxv = [k[1] * v[2] - k[2] * v[1], k[2] * v[0] - k[0] * v[2], k[0] * v[1] - k[1] * v[0]];
  return add(add(mul(v, c), mul(kxv, s)), mul(k, dot(k, v) * (1 - c)));
}

// ---- camera: exactly the scene's at yaw = pitch = 0, zoom = 1; orbit rotates the whole frame ----
const cam0 = CFG.camera;
const E0 = cam0.eye, R0 = cam0.basis[0], U0 = cam0.basis[1], B0 = cam0.basis[2];
let pivot = E0;
if (CFG.object.center) {
  const along = dot(sub(CFG.object.center, E0), mul(B0, -1));
  pivot = sub(E0, mul(B0, along > 0 ? along : norm(sub(CFG.object.center, E0)) || 1));
}
const view = {yaw: 0, pitch: 0, zoom: 1};
function currentCamera() {
  const rot = v => rotate(rotate(v, R0, view.pitch), U0, view.yaw);
  const off = mul(rot(sub(E0, pivot)), view.zoom);
  return {eye: add(pivot, off), r: rot(R0), u: rot(U0), b: rot(B0)};
}

// ---- state: the model and every model's parameters ----
const state = {model: CFG.model, params: JSON.parse(JSON.stringify(CFG.models)), interfaces: CFG.interfaces, tir: CFG.tir};
function resetParams() { state.params = JSON.parse(JSON.stringify(CFG.models)); state.interfaces = CFG.interfaces; state.tir = CFG.tir; }

function fail(msg) {
  document.getElementById('err').textContent = msg;
  report({status: 'error', error: msg});
  throw new Error(msg);
}

const gl = canvas.getContext('webgl2',
  {antialias: false, preserveDrawingBuffer: true, alpha: false, premultipliedAlpha: false, depth: true});
if (!gl) fail('WebGL2 is not available in this browser');

function compile(vs, fs) {
  const mk = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) fail('shader compile error: ' + gl.getShaderInfoLog(s));
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, mk(gl.VERTEX_SHADER, vs));
  gl.attachShader(p, mk(gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) fail('program link error: ' + gl.getProgramInfoLog(p));
  const loc = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; ++i) { const name = gl.getActiveUniform(p, i).name; loc[name] = gl.getUniformLocation(p, name); }
  return {p, loc};
}

function setUniforms(prog, cam, W, H) {
  const L = prog.loc, P = state.params, m = state.model;
  gl.useProgram(prog.p);
  const f1 = (n, v) => { if (L[n]) gl.uniform1f(L[n], v); };
  const i1 = (n, v) => { if (L[n]) gl.uniform1i(L[n], v); };
  const v3 = (n, v) => { if (L[n]) { const a = Array.isArray(v) ? v : [v, v, v]; gl.uniform3f(L[n], a[0], a[1], a[2]); } };
  i1('env', 0);
  if (L.resolution) gl.uniform2f(L.resolution, W, H);
  v3('cam_eye', cam.eye); v3('cam_right', cam.r); v3('cam_up', cam.u); v3('cam_back', cam.b);
  f1('tan_half_fov', cam0.tan_half_fov);
  i1('model', CFG.codes[m]);
  const ref = (m === 'glass' || m === 'fresnel' || m === 'dispersion') ? P[m] : P.fresnel;
  v3('eta_ratio', ref.eta); i1('eta_rgb', Array.isArray(ref.eta) ? 1 : 0);
  const fr = (m === 'fresnel' || m === 'dispersion') ? P[m] : P.fresnel;
  f1('fresnel_bias', fr.bias); f1('fresnel_scale', fr.scale); f1('fresnel_power', fr.power);
  const g = P.glossy;
  f1('glossy_weight', g.w); v3('ambient', g.ambient); v3('diffuse', g.diffuse); v3('specular', g.specular); f1('shininess', g.shininess);
  i1('interfaces', state.interfaces); i1('tir_black', state.tir === 'black' ? 1 : 0); i1('exit_fresnel', CFG.exit === 'fresnel' ? 1 : 0);
}

function viewProjection(cam, aspect) {
  // gluLookAt view (rows r, u, b) and gluPerspective(fov_y, aspect, near, far), column-major.
  const c = CFG.object.center || [0, 0, 0], rad = CFG.object.radius || 1;
  const dist = norm(sub(c, cam.eye));
  const near = Math.max(dist - 1.5 * rad, 1e-3 * rad), far = dist + 1.5 * rad;
  const f = 1 / cam0.tan_half_fov;
  const Pm = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
  const r = cam.r, u = cam.u, b = cam.b, e = cam.eye;
  const V = [r[0], u[0], b[0], 0, r[1], u[1], b[1], 0, r[2], u[2], b[2], 0, -dot(r, e), -dot(u, e), -dot(b, e), 1];
  const out = new Float32Array(16);
  for (let i = 0; i < 4; ++i) for (let j = 0; j < 4; ++j) {
    let s = 0;
    for (let k = 0; k < 4; ++k) s += Pm[k * 4 + i] * V[j * 4 + k];
    out[j * 4 + i] = s;
  }
  return out;
}

let raycast = null, meshProg = null, meshVao = null, emptyVao = null;

function draw(W, H) {
  if (canvas.width !== W || canvas.height !== H) { canvas.width = W; canvas.height = H; }
  gl.viewport(0, 0, W, H);
  const cam = currentCamera();
  gl.activeTexture(gl.TEXTURE0);
  gl.disable(gl.DEPTH_TEST);
  setUniforms(raycast, cam, W, H);
  if (raycast.loc.show_object) gl.uniform1i(raycast.loc.show_object, CFG.mesh ? 0 : 1);
  gl.bindVertexArray(emptyVao);
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  if (CFG.mesh && state.model !== 'skybox') {
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LESS);
    gl.clear(gl.DEPTH_BUFFER_BIT);
    setUniforms(meshProg, cam, W, H);
    gl.uniformMatrix4fv(meshProg.loc.view_projection, false, viewProjection(cam, W / H));
    gl.bindVertexArray(meshVao);
    gl.drawArrays(gl.TRIANGLES, 0, CFG.mesh.count);
  }
  gl.bindVertexArray(null);
}

function setup() {
  const imgs = [0, 1, 2, 3, 4, 5].map(i => document.getElementById('face' + i));
  for (const im of imgs) if (!im.complete || !im.naturalWidth) fail('cannot decode cube-map face ' + im.id);
  const tex = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0);
  gl.bindTexture(gl.TEXTURE_CUBE_MAP, tex);
  // Faces as stored, top row first: no flips, no premultiplication, no colour conversion.
  gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
  gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  for (let i = 0; i < 6; ++i) {
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, i === CFG.flip_face);  // flip_face: a test control only
    gl.texImage2D(gl.TEXTURE_CUBE_MAP_POSITIVE_X + i, 0, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, imgs[i]);
  }
  gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_MIN_FILTER, gl[CFG.filter]);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_MAG_FILTER, CFG.filter === 'NEAREST' ? gl.NEAREST : gl.LINEAR);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_R, gl.CLAMP_TO_EDGE);
  if (CFG.filter === 'LINEAR_MIPMAP_LINEAR') gl.generateMipmap(gl.TEXTURE_CUBE_MAP);
  raycast = compile(CFG.programs.raycast[0], CFG.programs.raycast[1]);
  emptyVao = gl.createVertexArray();
  if (CFG.mesh) {
    meshProg = compile(CFG.mesh.vert, CFG.mesh.frag);
    const bin = atob(CFG.mesh.data);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; ++i) bytes[i] = bin.charCodeAt(i);
    meshVao = gl.createVertexArray();
    gl.bindVertexArray(meshVao);
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, bytes, gl.STATIC_DRAW);
    for (let a = 0; a < 7; ++a) { gl.enableVertexAttribArray(a); gl.vertexAttribPointer(a, 3, gl.FLOAT, false, 84, 12 * a); }
    gl.bindVertexArray(null);
  }
}

// ---- the interactive page ----
const fmt = v => (Array.isArray(v) ? v.map(x => x.toFixed(3)).join(', ') : (+v).toFixed(3));
const LABELS = {eta: 'eta_ratio', bias: 'fresnel_bias', scale: 'fresnel_scale', power: 'fresnel_power', w: 'glossy weight w',
                ambient: 'ambient', diffuse: 'diffuse', specular: 'specular', shininess: 'shininess'};
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    const dpr = window.devicePixelRatio || 1;
    draw(Math.max(1, Math.round(canvas.clientWidth * dpr)), Math.max(1, Math.round(canvas.clientHeight * dpr)));
  });
}
function el(tag, attrs, parent, text) {
  const e = document.createElement(tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}
function buildPanel() {
  const panel = document.getElementById('panel');
  panel.innerHTML = '';
  el('h1', {}, panel, 'diffenv viewer');
  el('div', {class: 'src'}, panel,
     (CFG.source ? CFG.source + ' \u00b7 ' : '') + CFG.object.kind.toLowerCase() + ' \u00b7 fitted/scene model: ' + CFG.model);
  const lm = el('label', {}, panel, 'model ');
  const sel = el('select', {}, lm);
  for (const m of Object.keys(CFG.codes)) { const o = el('option', {value: m}, sel, m); if (m === state.model) o.selected = true; }
  sel.onchange = () => { state.model = sel.value; buildPanel(); redraw(); };
  const P = state.params[state.model];
  for (const k of Object.keys(P)) {
    const vals = Array.isArray(P[k]) ? P[k] : [P[k]];
    const names = Array.isArray(P[k]) ? ['r', 'g', 'b'] : [''];
    const lab = el('label', {}, panel, LABELS[k] || k);
    if (state.model === CFG.model && CFG.stderr && CFG.stderr[k] != null)
      el('span', {class: 'fit'}, lab, '  (fitted ' + fmt(CFG.fitted[k]) + ' \u00b1 ' + fmt(CFG.stderr[k]) + ')');
    const [lo, hi, st] = CFG.ranges[k];
    vals.forEach((v, i) => {
      const row = el('div', {class: 'row'}, panel);
      if (names[i]) el('b', {}, row, names[i]);
      const s = el('input', {type: 'range', min: lo, max: hi, step: st, value: v}, row);
      const out = el('span', {}, row, (+v).toFixed(3));
      s.oninput = () => {
        const x = parseFloat(s.value);
        if (Array.isArray(P[k])) P[k][i] = x; else P[k] = x;
        out.textContent = x.toFixed(3);
        redraw();
      };
    });
  }
  if (['glass', 'fresnel', 'dispersion'].includes(state.model)) {
    const lt = el('label', {}, panel, 'total internal reflection ');
    const ts = el('select', {}, lt);
    for (const t of ['reflect', 'black']) { const o = el('option', {value: t}, ts, t); if (t === state.tir) o.selected = true; }
    ts.onchange = () => { state.tir = ts.value; redraw(); };
    if (CFG.object.closed) {
      const li = el('label', {}, panel);
      const cb = el('input', {type: 'checkbox'}, li);
      cb.checked = state.interfaces === 2;
      li.appendChild(document.createTextNode(' two interfaces (enter and leave)'));
      cb.onchange = () => { state.interfaces = cb.checked ? 2 : 1; redraw(); };
    }
  }
  const br = el('div', {class: 'row'}, panel);
  el('button', {}, br, 'reset view').onclick = () => { view.yaw = 0; view.pitch = 0; view.zoom = 1; redraw(); };
  el('button', {}, br, 'reset values').onclick = () => { resetParams(); buildPanel(); redraw(); };
  el('div', {class: 'src'}, panel, 'cube map: ' + CFG.filter.toLowerCase() + ', seamless (WebGL2)' +
     (CFG.edges === 'clamp' ? '; the scene asks for clamp edges, which WebGL2 cannot do' : ''));
}
function interactive() {
  buildPanel();
  let drag = null;
  canvas.addEventListener('pointerdown', e => {
    drag = [e.clientX, e.clientY];
    canvas.setPointerCapture(e.pointerId);
    canvas.style.cursor = 'grabbing';
  });
  canvas.addEventListener('pointerup', e => { drag = null; canvas.style.cursor = 'grab'; });
  canvas.addEventListener('pointermove', e => {
    if (!drag) return;
    const s = 2 * Math.PI / Math.max(canvas.clientHeight, 1) * 0.5;
    view.yaw -= (e.clientX - drag[0]) * s;
    view.pitch -= (e.clientY - drag[1]) * s;
    view.pitch = Math.max(-1.55, Math.min(1.55, view.pitch));
    drag = [e.clientX, e.clientY];
    redraw();
  });
  canvas.addEventListener('wheel', e => {
    e.preventDefault();
    view.zoom = Math.max(0.05, Math.min(20, view.zoom * Math.exp(e.deltaY * 0.001)));
    redraw();
  }, {passive: false});
  const resetView = () => { view.yaw = 0; view.pitch = 0; view.zoom = 1; redraw(); };
  canvas.addEventListener('dblclick', resetView);
  window.addEventListener('keydown', e => { if (e.key === 'r' || e.key === 'R') resetView(); });
  window.addEventListener('resize', redraw);
  redraw();
  requestAnimationFrame(() => requestAnimationFrame(() => report({status: 'ok', renderer: gl.getParameter(gl.RENDERER)})));
}

// ---- snapshot mode: each requested model at the scene camera, canvas.toDataURL() into the DOM ----
function snapshot() {
  const [W, H] = CFG.size;
  canvas.style.width = W + 'px';
  canvas.style.height = H + 'px';
  const images = {};
  for (const m of CFG.snapshot) {
    state.model = m;
    draw(W, H);
    gl.finish();
    images[m] = canvas.toDataURL('image/png');
  }
  const out = {status: 'ok', renderer: gl.getParameter(gl.RENDERER), size: [W, H], images: images};
  if (CFG.check && Object.keys(CFG.check).length) out.programs = checkPrograms(gl, CFG.check);
  report(out);
}

window.addEventListener('load', () => {
  try {
    setup();
    if (CFG.snapshot) snapshot(); else interactive();
  } catch (e) {
    try { fail(String((e && e.message) || e)); } catch (_) {}
  }
});
</script></body></html>
"""
)
