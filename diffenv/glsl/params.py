"""The material of every model of the viewer's switch, and its uniform tables with their comments.

The viewer and the exported programs show every model, not only the fitted one: the others take
the values they share with it (:func:`viewer_params`). The tables here are ``(type, name, value,
comment)`` rows, written into GLSL by :func:`diffenv.glsl.format.declarations`.
"""

from __future__ import annotations

import numpy as np

from ..materials import MODELS, Fresnel, make_params, params_to_dict

__all__ = ["MODEL_CODE", "VIEWER_MODELS", "format_stderr", "model_declarations", "raycast_declarations", "value_noter", "viewer_params"]

# The viewer's model switch, in order; the integer codes are the shader's `model` uniform.
VIEWER_MODELS = ("skybox", "mirror", "glass", "fresnel", "dispersion", "glossy", "dielectric")
MODEL_CODE = {m: i for i, m in enumerate(VIEWER_MODELS)}


def _scalar_eta(eta) -> float:
    """A scalar ``eta`` from a scalar or RGB one (the mean of the channels)."""
    e = np.asarray(eta, dtype=np.float64)
    return float(e) if e.ndim == 0 else float(e.mean())


def viewer_params(model: str, params=None, alternatives: dict | None = None) -> dict:
    """The material of every model of the viewer's switch, as ``{model: params pytree}``.

    ``model``'s own entry is ``params`` (``make_params`` defaults where absent); the others take
    what they share with it (``eta``; ``bias``, ``scale``, ``power``; the Phong terms), else
    their class defaults: a scalar-``eta`` model seen from dispersion takes the mean of the RGB
    ``eta`` (the dielectric keeps it RGB), dispersion seen from a scalar ``eta`` repeats it per
    channel. ``alternatives``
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
                kw["eta"] = _scalar_eta(e) if model == "dispersion" and m != "dielectric" else e.tolist()
        for k in ("bias", "scale", "power", "w", "ambient", "diffuse", "specular", "shininess"):
            if k in cls.names and k in d:
                kw[k] = d[k]
        out[m] = make_params(m, kw)
    for m, p in (alternatives or {}).items():
        out[m] = make_params(m, p)
    return out


def format_stderr(stderr, name) -> str:
    """``" +- 0.0012"`` (or ``" +- (a, b, c)"``) for ``stderr[name]``; ``""`` where there is none."""
    if not stderr or stderr.get(name) is None:
        return ""
    v = np.asarray(stderr[name], dtype=np.float64)
    if v.ndim == 0:
        return f" +- {v:.3g}"
    return " +- (" + ", ".join(f"{x:.3g}" for x in v.ravel()) + ")"


def value_noter(m: str, model: str, alternatives, word: str, stderr):
    """``note(name)``: the comment for parameter ``name`` of model ``m``, saying where its value comes from.

    ``model`` is the fitted (or the scene's) model and ``word`` ``"fitted"`` or ``"scene"``; the
    model's own values carry their standard error, values of other models say they come from
    it, or are diffenv defaults, or ``"given"`` (in ``alternatives``).
    """
    base = MODELS[model].names

    def note(name):
        if alternatives and m in alternatives:
            return "given"
        if m == model:
            return f"{word}{format_stderr(stderr, name)}"
        if name in base:
            extra = " (mean of the RGB eta)" if name == "eta" and model == "dispersion" and m not in ("dispersion", "dielectric") else ""
            return f"{word} {model} value{extra}"
        return "diffenv default"

    return note


def model_declarations(m: str, p, note=lambda name: ""):
    """The rows ``(type, name, value, comment)`` of model ``m``'s uniforms, with the lecture's names.

    ``p`` is ``m``'s parameter pytree; ``note(name)`` starts each comment. Skybox and mirror have
    none (``[]``); an RGB ``eta`` gives a ``vec3 eta_ratio``.
    """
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


def raycast_declarations(scene, params_by_model: dict, model: str):
    """The ray-casting program's material and option rows (one set for all models of the switch).

    ``eta`` comes from ``model`` where it refracts (the dielectric included), else from fresnel; the Fresnel terms from
    ``model`` where it has them, else from fresnel; the Phong terms from glossy. ``eta_ratio`` is
    always a ``vec3`` (a scalar repeated); ``eta_rgb`` is whether ``eta`` is RGB (one refraction per channel).
    """
    p = params_by_model
    eta_of = p[model] if model in ("glass", "fresnel", "dispersion", "dielectric") else p["fresnel"]
    eta = np.asarray(eta_of.eta, dtype=np.float64)
    fr = p[model] if model in ("fresnel", "dispersion") else p["fresnel"]
    gl = p["glossy"]
    return [
        ("int", "model", MODEL_CODE[model], "0 skybox, 1 mirror, 2 glass, 3 fresnel, 4 dispersion, 5 glossy, 6 dielectric"),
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
        ("int", "interfaces", int(scene.interfaces), "1: the lecture's single refraction; 2: enter and leave (dielectric: the chain)"),
        ("bool", "tir_black", scene.tir == "black", 'TIR policy: false = "reflect" (default), true = "black"'),
        ("bool", "exit_fresnel", scene.exit == "fresnel", 'interfaces=2: weight the exit by 1 - w (exit="fresnel")'),
    ]
