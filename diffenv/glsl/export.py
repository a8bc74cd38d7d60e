"""The files of ``diffenv export-glsl``: the programs for both dialects, the values, the faces and a README.

Nothing is written here: :func:`export_glsl` returns the files as ``{relative path: text or
bytes}`` and the command line writes them.
"""

from __future__ import annotations

import json

import numpy as np

from ..faces import FACE_NAMES
from ..geometry import Mesh
from ..materials import params_to_dict
from .format import VERSIONS
from .params import format_stderr, model_declarations, value_noter, viewer_params
from .programs import fragment_program, raycast_program, vertex_program
from .viewer import face_pngs

__all__ = ["export_glsl"]


def export_glsl(
    scene, params=None, *, stderr: dict | None = None, source: str | None = None, fitted: bool = True, envmap: bool = True
) -> dict[str, str | bytes]:
    """The files of ``diffenv export-glsl`` as ``{relative path: text or bytes}`` (nothing is written).

    For each GLSL version (``glsl300es/``, ``glsl330/``): ``environment.vert`` (the lecture's
    vertex program), ``mirror.frag``, ``glass.frag``, ``fresnel.frag``, ``dispersion.frag``,
    ``glossy.frag``, ``dielectric.frag`` (the lecture's fragment programs and the dielectric's
    one-interface program, with ``params`` written in for the scene's
    model and values derived from them for the others, see :func:`viewer_params`) and
    ``raycast.vert``/``raycast.frag`` (the viewer's ray caster for an analytic object; absent for
    meshes). Also ``params.json`` (the values), ``README.md`` and, with ``envmap=True``, the
    cube-map faces as ``envmap/posx.png`` ... (8-bit, as the viewer uploads them). ``fitted``
    says whether the values are fitted (``False``: the scene's own), which the comments state.
    """
    model = scene.model
    word = "fitted" if fitted else "scene"
    pbm = viewer_params(model, params)
    files: dict[str, str | bytes] = {}
    analytic = not isinstance(scene.geometry, Mesh)
    for ver in VERSIONS:
        files[f"{ver}/environment.vert"] = vertex_program(ver)
        for m in ("mirror", "glass", "fresnel", "dispersion", "glossy", "dielectric"):
            note = value_noter(m, model, None, word, stderr)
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
                "uniforms": {m: {n: np.asarray(v).tolist() for _, n, v, _ in model_declarations(m, pbm[m])} for m in pbm if m != "skybox"},
            },
            indent=2,
        )
        + "\n"
    )
    if envmap:
        for name, png in zip(FACE_NAMES, face_pngs(scene.envmap), strict=True):
            files[f"envmap/{name}.png"] = png
    files["README.md"] = _readme(scene, pbm[model], stderr, source, word, analytic, envmap)
    return files


def _readme(scene, p, stderr, source, word, analytic, envmap) -> str:
    """The export's README.md: the values, what each file is, and how to upload the cube map."""
    model = scene.model
    vals = "\n".join(
        f"| `{k}` | {json.dumps(v)} | {format_stderr(stderr, k).replace(' +- ', '') or '-'} |" for k, v in params_to_dict(p).items()
    )
    rc = (
        "- `raycast.vert` + `raycast.frag`: the program of `diffenv view` for this scene's analytic object, which\n"
        '  matches `diffenv render` (with `edges="seamless"`) to 1/255: draw one triangle\n'
        "  (`glDrawArrays(GL_TRIANGLES, 0, 3)`, no attributes) and set `env` and `resolution` (the viewport\n"
        "  size); the camera (`cam_*`, `tan_half_fov`) and the material are written in. `model` switches the\n"
        "  model (0 skybox, 1 mirror, 2 glass, 3 fresnel, 4 dispersion, 5 glossy, 6 dielectric); `show_object = false`\n"
        "  draws only the environment (a background pass under a mesh). With `interfaces = 2` the dielectric\n"
        "  follows its chain of internal reflections (`MAX_BOUNCES`).\n"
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
- `dielectric.frag`: the dielectric model at one interface, `F * reflection + (1 - F) * refraction`
  with the exact unpolarised Fresnel reflectance `F` (`fresnel_dielectric`, from `eta_ratio` alone;
  an RGB `eta_ratio` weights and refracts each channel on its own). Inputs as above.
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
