"""GLSL parity: the lecture's shader programs and a WebGL2 viewer page, built from a Scene and a material.

Everything here is pure string building (plus PNG encoding of the cube-map faces for the page):
no files are written and no browser is started; the command line (``diffenv export-glsl`` and
``diffenv view``) does that. The modules:

* :mod:`~diffenv.glsl.format`: GLSL literals, the two dialects' headers, material declarations;
* :mod:`~diffenv.glsl.params`: every model's material for the viewer's switch, uniform tables;
* :mod:`~diffenv.glsl.geometry`: ``hit_object`` for spheres, tori and planes;
* :mod:`~diffenv.glsl.programs`: the lecture's programs, the ray caster, the mesh pass;
* :mod:`~diffenv.glsl.export`: the files of ``diffenv export-glsl``;
* :mod:`~diffenv.glsl.viewer`: the viewer page and the compile-check page;
* :mod:`~diffenv.glsl.sources`: the GLSL, HTML and JavaScript files in ``src/`` and their
  ``@@NAME@@`` placeholders.

The programs use the formulas of docs/conventions.md section 3 exactly as :mod:`diffenv.optics`
and :mod:`diffenv.shading` do, and the viewer uploads the cube-map faces by the face rule of
docs/conventions.md section 2. Two GLSL dialects are produced: GLSL ES 3.00 (WebGL2, GLES 3)
and GLSL 3.30 core (desktop GL).
"""

from .export import export_glsl
from .format import VERSIONS, float_literal
from .params import VIEWER_MODELS, viewer_params
from .programs import fragment_program, raycast_program, vertex_program
from .viewer import compile_check_html, face_pngs, viewer_html

__all__ = [
    "VERSIONS",
    "VIEWER_MODELS",
    "compile_check_html",
    "export_glsl",
    "face_pngs",
    "float_literal",
    "fragment_program",
    "raycast_program",
    "vertex_program",
    "viewer_html",
    "viewer_params",
]
