"""diffenv: a differentiable environment-map renderer (cube maps, GLSL optics, JAX)."""

from ._errors import InputError as InputError
from ._math import safe_div as safe_div
from ._math import safe_normalize as safe_normalize
from ._math import safe_pow as safe_pow
from ._math import safe_sqrt as safe_sqrt
from .camera import Camera as Camera
from .cubemap import FACE_NAMES as FACE_NAMES
from .cubemap import CubeMap as CubeMap
from .cubemap import cube_face_st as cube_face_st
from .environments import procedural_envmap as procedural_envmap
from .environments import ramp_envmap as ramp_envmap
from .geometry import Hits as Hits
from .geometry import Mesh as Mesh
from .geometry import Plane as Plane
from .geometry import Sphere as Sphere
from .geometry import Torus as Torus
from .glsl import export_glsl as export_glsl
from .glsl import viewer_html as viewer_html
from .materials import MODELS as MODELS
from .materials import Dispersion as Dispersion
from .materials import Fresnel as Fresnel
from .materials import Glass as Glass
from .materials import Glossy as Glossy
from .materials import Mirror as Mirror
from .materials import Skybox as Skybox
from .materials import make_params as make_params
from .optics import Light as Light
from .optics import fresnel_weight as fresnel_weight
from .optics import phong as phong
from .optics import reflect as reflect
from .optics import refract as refract
from .optics import tir_mask as tir_mask
from .presets import PRESETS as PRESETS
from .presets import Preset as Preset
from .presets import apply_preset as apply_preset
from .presets import get_preset as get_preset
from .render import GeometryPass as GeometryPass
from .render import Scene as Scene
from .render import render as render
from .render import trace as trace
from .sampling import sample as sample
from .scene import SceneFile as SceneFile
from .scene import load_scene as load_scene

__version__ = "0.1.0"
