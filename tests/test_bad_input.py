"""Bad input, class by class: a one-line error naming the file and field (or option), exit code 2,
no traceback, and the user's folder byte-identical afterwards with no temporary files left.

Each row of ``CLI_CASES`` builds its inputs in a fresh copy of a small valid fit folder (one 8x8
view of a glass sphere in an 8^2 procedural environment), runs ``diffenv ...`` in-process and
checks:

* the exit code is 2 (``argparse`` usage errors included);
* stderr is exactly one line, starts with ``diffenv <command>: error:`` and contains every
  fragment the row names (the file, the field or option, what was expected);
* nothing was raised out of ``main`` (which is what a traceback would be);
* every file in the folder has the same bytes as before and no file or folder was added.

``API_CASES`` do the same through the Python API: the exception type, one line, the fragments.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import diffenv
from diffenv.images import write_image
from diffenv_cli.main import main

SCENE = {
    "model": "glass",
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "envmap": {"procedural": "studio", "size": 8},
    "cameras": [{"eye": [0, 0, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40, "width": 8, "height": 8, "image": "view0.png"}],
}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A valid fit folder: scene.json and view0.png (the sphere at eta 0.7)."""
    d = tmp_path_factory.mktemp("base")
    (d / "scene.json").write_text(json.dumps(SCENE))
    sf = diffenv.load_scene(d / "scene.json")
    write_image(d / "view0.png", np.asarray(diffenv.render(sf.scenes[0], {"eta": 0.7})))
    return d


def _snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def _scene(d: Path, edit=None, **top):
    s = json.loads(json.dumps(SCENE))
    s.update(top)
    if edit is not None:
        edit(s)
    (d / "scene.json").write_text(json.dumps(s))


def _cam(**kw):
    def edit(s):
        s["cameras"][0].update(kw)

    return edit


def _geom(**kw):
    def edit(s):
        s["geometry"] = kw

    return edit


def _env(**kw):
    def edit(s):
        s["envmap"] = kw

    return edit


def _faces(d: Path, names, size=4, sizes=None):
    f = d / "faces"
    f.mkdir()
    rng = np.random.default_rng(0)
    for i, n in enumerate(names):
        s = sizes[i] if sizes else size
        write_image(f / n, rng.uniform(0, 1, (s, s, 3)))
    return f


def _png(path: Path, arr):
    write_image(path, np.asarray(arr, float), force=True)


# -- the table: (id, setup(d) -> argv, fragments that the one-line error must contain) -------------
def _fit(d, *extra):
    return ["fit", str(d), *extra]


def c_folder_missing(d):
    return _fit(d / "nope")


def c_no_scene(d):
    (d / "scene.json").unlink()
    return _fit(d)


def c_scene_not_json(d):
    (d / "scene.json").write_text("{not json")
    return _fit(d)


def c_scene_empty(d):
    (d / "scene.json").write_text("")
    return _fit(d)


def c_scene_list(d):
    (d / "scene.json").write_text("[1, 2]")
    return _fit(d)


def c_unknown_key(d):
    _scene(d, colour="red")
    return _fit(d)


def c_targets_encoding_unknown(d):
    _scene(d, targets={"encoding": "gamma22"})
    return _fit(d)


def c_targets_srgb_on_float(d):
    np.save(d / "view0.npy", np.zeros((8, 8, 3), np.float32))
    _scene(d, targets={"encoding": "srgb"}, edit=lambda s: s["cameras"][0].update(image="view0.npy"))
    return _fit(d)


def c_camera_and_cameras(d):
    _scene(d, camera=SCENE["cameras"][0])
    return _fit(d)


def c_cameras_empty(d):
    _scene(d, cameras=[])
    return _fit(d)


def c_second_camera_up(d):
    def edit(s):
        s["cameras"].append(dict(s["cameras"][0], up=[0, 1]))

    _scene(d, edit)
    return _fit(d)


def c_camera_fov(d):
    _scene(d, _cam(fov_y=200))
    return _fit(d)


def c_camera_width_zero(d):
    _scene(d, _cam(width=0))
    return _fit(d)


def c_camera_width_float(d):
    _scene(d, _cam(width=8.5))
    return _fit(d)


def c_camera_huge(d):
    _scene(d, _cam(width=100000, height=100000))
    return _fit(d)


def c_camera_eye_huge(d):
    _scene(d, _cam(eye=[0, 0, 1e300]))
    return _fit(d)


def c_camera_eye_equals_target(d):
    _scene(d, _cam(eye=[0, 0, 0]))
    return _fit(d)


def c_geometry_type(d):
    _scene(d, _geom(type="cube"))
    return _fit(d)


def c_sphere_radius_negative(d):
    _scene(d, _geom(type="sphere", center=[0, 0, 0], radius=-1))
    return _fit(d)


def c_sphere_radius_huge(d):
    _scene(d, _geom(type="sphere", center=[0, 0, 0], radius=1e308))
    return _fit(d)


def c_sphere_center_huge(d):
    _scene(d, _geom(type="sphere", center=[1e308, 0, 0], radius=1))
    return _fit(d)


def c_sphere_center_nan(d):
    (d / "scene.json").write_text(json.dumps(SCENE).replace('"center": [0, 0, 0]', '"center": [NaN, 0, 0]'))
    return _fit(d)


def c_sphere_radius_string(d):
    _scene(d, _geom(type="sphere", center=[0, 0, 0], radius="1"))
    return _fit(d)


def c_mesh_missing(d):
    _scene(d, _geom(type="mesh", path="nope.obj"))
    return _fit(d)


def c_mesh_garbage(d):
    (d / "blob.obj").write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    _scene(d, _geom(type="mesh", path="blob.obj"))
    return _fit(d)


def c_mesh_text_stl(d):
    (d / "notes.stl").write_text("these are my notes, not a mesh\n")
    _scene(d, _geom(type="mesh", path="notes.stl"))
    return _fit(d)


def c_mesh_scale_zero(d):
    import trimesh

    trimesh.creation.icosphere(1).export(d / "ball.ply")
    _scene(d, _geom(type="mesh", path="ball.ply", scale=0))
    return _fit(d)


def c_env_folder_missing(d):
    _scene(d, _env(folder="nope"))
    return _fit(d)


def c_env_five_faces(d):
    _faces(d, ["posx.png", "negx.png", "posy.png", "negy.png", "posz.png"])
    _scene(d, _env(folder="faces"))
    return _fit(d)


def c_env_duplicate_face(d):
    _faces(d, ["posx.png", "negx.png", "posy.png", "negy.png", "posz.png", "negz.png", "right.png"])
    _scene(d, _env(folder="faces"))
    return _fit(d)


def c_env_face_not_square(d):
    f = _faces(d, ["posx.png", "negx.png", "posy.png", "negy.png", "posz.png", "negz.png"])
    _png(f / "posy.png", np.zeros((4, 6, 3)))
    _scene(d, _env(folder="faces"))
    return _fit(d)


def c_env_face_sizes_differ(d):
    _faces(d, ["posx.png", "negx.png", "posy.png", "negy.png", "posz.png", "negz.png"], sizes=[4, 4, 4, 4, 4, 8])
    _scene(d, _env(folder="faces"))
    return _fit(d)


def c_env_equirect_not_2to1(d):
    _png(d / "pano.png", np.full((10, 12, 3), 0.5))
    _scene(d, _env(equirect="pano.png", size=4))
    return _fit(d)


def c_env_procedural_huge(d):
    _scene(d, _env(procedural="studio", size=10**9))
    return _fit(d)


def c_env_procedural_unknown(d):
    _scene(d, _env(procedural="beach", size=8))
    return _fit(d)


def c_env_two_sources(d):
    _scene(d, _env(procedural="studio", folder="faces"))
    return _fit(d)


def c_render_filter(d):
    _scene(d, render={"filter": "cubic"})
    return _fit(d)


def c_render_interfaces(d):
    _scene(d, render={"interfaces": 3})
    return _fit(d)


def c_interfaces2_open_plane(d):
    _scene(d, _geom(type="plane", point=[0, 0, 0], normal=[0, 0, 1]), render={"interfaces": 2})
    return _fit(d)


def c_exit_fresnel_glass(d):
    _scene(d, render={"interfaces": 2, "exit": "fresnel"})
    return _fit(d)


def c_model_unknown(d):
    _scene(d, model="velvet")
    return _fit(d)


def c_params_string(d):
    _scene(d, params={"eta": "0.6"})
    return _fit(d)


def c_params_unknown(d):
    _scene(d, params={"eta": 0.6, "roughness": 0.1})
    return _fit(d)


def c_params_missing(d):
    _scene(d, model="fresnel", params={"eta": 0.6, "bias": 0.1})
    return ["render", str(d / "scene.json"), "-o", str(d / "out.png")]


def c_params_eta_two(d):
    _scene(d, params={"eta": [0.6, 0.7]})
    return _fit(d)


def c_target_missing(d):
    (d / "view0.png").unlink()
    return _fit(d)


def c_no_image_field(d):
    def edit(s):
        del s["cameras"][0]["image"]

    _scene(d, edit)
    return _fit(d)


def c_target_wrong_size(d):
    _png(d / "view0.png", np.zeros((6, 8, 3)))
    return _fit(d)


def c_target_grey(d):
    _png(d / "view0.png", np.full((8, 8), 0.5))
    return _fit(d)


def c_target_nan(d):
    a = np.full((8, 8, 3), 0.5)
    a[2, 3, 1] = np.nan
    np.save(d / "view0.npy", a)
    _scene(d, _cam(image="view0.npy"))
    return _fit(d)


def c_target_nan_under_weight(d):
    a = np.full((8, 8, 3), 0.5)
    a[2, 3, 1] = np.inf
    np.save(d / "view0.npy", a)
    m = np.zeros((8, 8))
    m[2, 3] = 1.0
    _png(d / "mask0.png", m)
    _scene(d, _cam(image="view0.npy", mask="mask0.png"))
    return _fit(d)


def c_target_garbage(d):
    (d / "view0.png").write_bytes(b"\x89PNG not really")
    return _fit(d)


def c_mask_wrong_size(d):
    _png(d / "mask0.png", np.ones((4, 4)))
    _scene(d, _cam(mask="mask0.png"))
    return _fit(d)


def c_mask_all_zero(d):
    _png(d / "mask0.png", np.zeros((8, 8)))
    _scene(d, _cam(mask="mask0.png"))
    return _fit(d)


def c_view_without_object(d):
    _scene(d, _cam(target=[0, 0, 8]))
    return _fit(d)


def c_truth_not_json(d):
    (d / "truth.json").write_text("{")
    return _fit(d)


def c_truth_params_list(d):
    (d / "truth.json").write_text(json.dumps({"params": [1, 2]}))
    return _fit(d)


def c_init_eta_two(d):
    return _fit(d, "--init", "eta=1,2")


def c_free_mesh_name_on_sphere(d):
    return _fit(d, "--free", "eta,geometry.scale")


def c_free_repeated(d):
    return _fit(d, "--free", "eta,eta")


def c_init_exposure_negative(d):
    return _fit(d, "--free", "eta,exposure", "--init", "exposure=-2")


def c_mask_object_too_small(d):
    _scene(d, edit=lambda s: s["geometry"].update(radius=0.05))
    return _fit(d, "--mask", "object")


def c_init_unknown(d):
    return _fit(d, "--init", "roughness=0.2")


def c_init_out_of_scan(d):
    return _fit(d, "--init", "eta=5,5,5")


def c_init_negative(d):
    return _fit(d, "--init", "eta=-0.5")


def c_init_no_equals(d):
    return _fit(d, "--init", "eta")


def c_init_not_number(d):
    return _fit(d, "--init", "eta=glass")


def c_fix_eta_two(d):
    return _fit(d, "--fix", "eta=0.6,0.7")


def c_fix_unknown(d):
    return _fit(d, "--fix", "power=2")


def c_max_steps_zero(d):
    return _fit(d, "--max-steps", "0")


def c_sigma_tol_negative(d):
    return _fit(d, "--sigma-tol", "-0.5")


def c_model_option_unknown(d):
    return _fit(d, "--model", "velvet")


def c_out_is_file(d):
    (d / "result.txt").write_text("keep me")
    return _fit(d, "--out", str(d / "result.txt"))


def c_out_under_file(d):
    (d / "result.txt").write_text("keep me")
    return _fit(d, "--out", str(d / "result.txt" / "fit"))


def c_result_exists(d):
    (d / "fit").mkdir()
    (d / "fit" / "result.json").write_text('{"model": "glass"}')
    return _fit(d)


def c_resume_without_result(d):
    return _fit(d, "--resume")


def c_resume_other_model(d):
    (d / "fit").mkdir()
    (d / "fit" / "result.json").write_text(json.dumps({"model": "fresnel", "params": {"eta": 0.7, "bias": 0.1, "scale": 0.9, "power": 2}}))
    return _fit(d, "--resume")


def c_render_scene_missing(d):
    return ["render", str(d / "nope.json"), "-o", str(d / "x.png")]


def c_render_out_suffix(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "x.txt")]


def c_render_out_folder(d):
    (d / "outdir").mkdir()
    return ["render", str(d / "scene.json"), "-o", str(d / "outdir")]


def c_render_out_exists(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "view0.png")]


def c_render_out_under_file(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "view0.png" / "x.png")]


def c_render_camera_index(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "x.png"), "--camera", "5"]


def c_render_size(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "x.png"), "--size", "0x5"]


def c_render_spp_zero(d):
    return ["render", str(d / "scene.json"), "-o", str(d / "x.png"), "--spp", "0"]


def c_render_scene_is_folder(d):
    return ["render", str(d), "-o", str(d / "x.png")]


def c_export_result_not_json(d):
    (d / "result.json").write_text("nope")
    return ["export-glsl", str(d / "result.json"), "-o", str(d / "shaders")]


def c_export_result_unknown_model(d):
    (d / "result.json").write_text(json.dumps({"model": "velvet", "params": {}}))
    return ["export-glsl", str(d / "result.json"), "-o", str(d / "shaders")]


def c_view_out_exists(d):
    (d / "page.html").write_text("<p>mine</p>")
    return ["view", str(d / "scene.json"), "-o", str(d / "page.html")]


def c_bench_size_zero(d):
    return ["bench", "--size", "0"]


def c_bench_plot_suffix(d):
    return ["bench", "--quick", "--plot", str(d / "plot.txt")]


def c_no_subcommand(d):
    return []


def c_unknown_subcommand(d):
    return ["paint"]


CLI_CASES = [
    ("fit folder missing", c_folder_missing, ["nope", "not found"]),
    ("no scene.json", c_no_scene, ["scene.json"]),
    ("scene not JSON", c_scene_not_json, ["scene.json", "JSON"]),
    ("scene empty", c_scene_empty, ["scene.json"]),
    ("scene is a list", c_scene_list, ["scene.json", "object"]),
    ("unknown scene key", c_unknown_key, ["scene.json", "colour"]),
    ("targets.encoding unknown", c_targets_encoding_unknown, ["scene.json", "targets.encoding", "gamma22"]),
    ("srgb targets that are float", c_targets_srgb_on_float, ["scene.json", "targets.encoding", "view0.npy", "float"]),
    ("camera and cameras", c_camera_and_cameras, ["scene.json", "camera"]),
    ("cameras empty", c_cameras_empty, ["scene.json", "cameras"]),
    ("cameras[1].up", c_second_camera_up, ["scene.json", "cameras[1].up"]),
    ("fov out of range", c_camera_fov, ["scene.json", "cameras[0].fov_y"]),
    ("width zero", c_camera_width_zero, ["scene.json", "cameras[0].width"]),
    ("width not an integer", c_camera_width_float, ["scene.json", "cameras[0].width"]),
    ("camera too large", c_camera_huge, ["scene.json", "cameras[0]"]),
    ("eye out of range", c_camera_eye_huge, ["scene.json", "cameras[0].eye"]),
    ("eye equals target", c_camera_eye_equals_target, ["scene.json", "cameras[0]"]),
    ("geometry type", c_geometry_type, ["scene.json", "geometry.type", "cube"]),
    ("radius negative", c_sphere_radius_negative, ["scene.json", "geometry.radius"]),
    ("radius 1e308", c_sphere_radius_huge, ["scene.json", "geometry.radius"]),
    ("centre 1e308", c_sphere_center_huge, ["scene.json", "geometry.center"]),
    ("centre NaN", c_sphere_center_nan, ["scene.json", "geometry.center"]),
    ("radius a string", c_sphere_radius_string, ["scene.json", "geometry.radius"]),
    ("mesh missing", c_mesh_missing, ["scene.json", "geometry.path", "nope.obj"]),
    ("mesh garbage", c_mesh_garbage, ["blob.obj", "mesh"]),
    ("mesh text as stl", c_mesh_text_stl, ["notes.stl", "mesh"]),
    ("mesh scale zero", c_mesh_scale_zero, ["scene.json", "geometry.scale"]),
    ("env folder missing", c_env_folder_missing, ["nope"]),
    ("env five faces", c_env_five_faces, ["faces", "negz"]),
    ("env duplicate face", c_env_duplicate_face, ["posx.png", "right.png"]),
    ("env face not square", c_env_face_not_square, ["posy.png", "square"]),
    ("env face sizes differ", c_env_face_sizes_differ, ["faces", "size"]),
    ("equirect not 2:1", c_env_equirect_not_2to1, ["pano.png", "2:1"]),
    ("procedural size 1e9", c_env_procedural_huge, ["scene.json", "envmap.size"]),
    ("procedural unknown", c_env_procedural_unknown, ["scene.json", "envmap.procedural", "beach"]),
    ("two env sources", c_env_two_sources, ["scene.json", "envmap"]),
    ("filter unknown", c_render_filter, ["scene.json", "filter", "cubic"]),
    ("interfaces 3", c_render_interfaces, ["scene.json", "interfaces"]),
    ("interfaces 2 on a plane", c_interfaces2_open_plane, ["scene.json", "interfaces", "closed"]),
    ("exit fresnel with glass", c_exit_fresnel_glass, ["scene.json", "exit"]),
    ("model unknown", c_model_unknown, ["scene.json", "model", "velvet"]),
    ("params string", c_params_string, ["scene.json", "params.eta"]),
    ("params unknown", c_params_unknown, ["scene.json", "params", "roughness"]),
    ("params missing", c_params_missing, ["scene.json", "params", "power", "scale"]),
    ("params eta of 2", c_params_eta_two, ["scene.json", "params.eta"]),
    ("target missing", c_target_missing, ["view0.png", "not found"]),
    ("no image field", c_no_image_field, ["image"]),
    ("target wrong size", c_target_wrong_size, ["view0.png", "8x6"]),
    ("target grey", c_target_grey, ["view0.png", "channel"]),
    ("target NaN", c_target_nan, ["view0.npy", "NaN"]),
    ("target Inf where the mask weighs", c_target_nan_under_weight, ["view0.npy", "NaN/Inf", "where the mask gives weight"]),
    ("target garbage", c_target_garbage, ["view0.png"]),
    ("mask wrong size", c_mask_wrong_size, ["mask0.png", "4x4"]),
    ("mask all zero", c_mask_all_zero, ["mask0.png"]),
    ("object not in view", c_view_without_object, ["cameras[0]", "object"]),
    ("truth not JSON", c_truth_not_json, ["truth.json", "JSON"]),
    ("truth params a list", c_truth_params_list, ["truth.json", "params"]),
    ("--init eta=1,2", c_init_eta_two, ["--init", "eta"]),
    ("--init unknown", c_init_unknown, ["--init", "roughness"]),
    ("--free geometry.scale of a sphere", c_free_mesh_name_on_sphere, ["--free", "geometry.scale", "geometry.radius"]),
    ("--free repeated", c_free_repeated, ["--free", "repeated"]),
    ("--init exposure negative", c_init_exposure_negative, ["--init exposure", "outside"]),
    ("--mask object empty", c_mask_object_too_small, ["scene.json", "cameras[0]", "--mask object", "empty"]),
    ("--init out of the scan", c_init_out_of_scan, ["--init", "eta"]),
    ("--init negative", c_init_negative, ["--init", "eta"]),
    ("--init without =", c_init_no_equals, ["--init"]),
    ("--init not a number", c_init_not_number, ["--init", "glass"]),
    ("--fix eta of 2", c_fix_eta_two, ["--fix", "eta"]),
    ("--fix unknown", c_fix_unknown, ["--fix", "power"]),
    ("--max-steps 0", c_max_steps_zero, ["--max-steps"]),
    ("--sigma-tol negative", c_sigma_tol_negative, ["--sigma-tol", ">= 0", "-0.5"]),
    ("--model unknown", c_model_option_unknown, ["--model", "velvet"]),
    ("--out is a file", c_out_is_file, ["result.txt"]),
    ("--out under a file", c_out_under_file, ["result.txt"]),
    ("result exists", c_result_exists, ["result.json", "--force"]),
    ("--resume without result", c_resume_without_result, ["result.json"]),
    ("--resume other model", c_resume_other_model, ["result.json", "fresnel"]),
    ("render: scene missing", c_render_scene_missing, ["nope.json"]),
    ("render: -o x.txt", c_render_out_suffix, ["x.txt"]),
    ("render: -o a folder", c_render_out_folder, ["outdir"]),
    ("render: -o exists", c_render_out_exists, ["view0.png", "--force"]),
    ("render: -o under a file", c_render_out_under_file, ["view0.png"]),
    ("render: --camera 5", c_render_camera_index, ["--camera", "5"]),
    ("render: --size 0x5", c_render_size, ["--size"]),
    ("render: --spp 0", c_render_spp_zero, ["--spp"]),
    ("render: scene is a folder", c_render_scene_is_folder, ["case"]),
    ("export-glsl: result not JSON", c_export_result_not_json, ["result.json", "JSON"]),
    ("export-glsl: unknown model", c_export_result_unknown_model, ["result.json", "velvet"]),
    ("view: -o exists", c_view_out_exists, ["page.html", "--force"]),
    ("bench: --size 0", c_bench_size_zero, ["--size"]),
    ("bench: --plot x.txt", c_bench_plot_suffix, ["plot.txt"]),
    ("no subcommand", c_no_subcommand, ["command"]),
    ("unknown subcommand", c_unknown_subcommand, ["paint"]),
]


@pytest.mark.parametrize("setup,fragments", [pytest.param(s, f, id=i) for i, s, f in CLI_CASES])
def test_cli_bad_input(base, tmp_path, capsys, setup, fragments):
    d = tmp_path / "case"
    shutil.copytree(base, d)
    argv = setup(d)
    before = _snapshot(d)
    try:
        code = main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    print(f"exit {code}; stderr: {err!r}")
    assert code == 2
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}"
    assert "Traceback" not in err
    assert lines[0].startswith("diffenv"), lines[0]
    assert "error:" in lines[0]
    for frag in fragments:
        assert frag in lines[0], f"{frag!r} not named in {lines[0]!r}"
    assert _snapshot(d) == before, "the folder changed (a file was written, changed or left behind)"


# -- the Python API ------------------------------------------------------------------------------
def _api_scene():
    cam = diffenv.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), up=(0, 1, 0), fov_y=40, width=8, height=8)
    return diffenv.Scene(cam, diffenv.Sphere((0, 0, 0), 1.0), diffenv.procedural_envmap(8), "glass")


def a_fit_init_eta_two():
    import fitting

    fitting.fit(_api_scene(), np.zeros((8, 8, 3)), init={"eta": [0.7, 0.7]})


def a_fit_fixed_eta_two():
    import fitting

    fitting.fit(_api_scene(), np.zeros((8, 8, 3)), fixed={"eta": [0.7, 0.7]})


def a_fit_mask_zero():
    import fitting

    fitting.fit(_api_scene(), np.zeros((8, 8, 3)), masks=[np.zeros((8, 8))])


def a_fit_target_shape():
    import fitting

    fitting.fit(_api_scene(), np.zeros((6, 8, 3)))


def a_render_params_string():
    diffenv.render(_api_scene(), {"eta": "0.6"})


def a_render_params_unknown():
    diffenv.render(_api_scene(), {"eta": 0.6, "bias": 0.1})


def a_sphere_radius_huge():
    diffenv.Sphere((0, 0, 0), 1e308)


def a_sphere_center_nan():
    diffenv.Sphere((np.nan, 0, 0), 1.0)


def a_equirect_not_2to1():
    diffenv.CubeMap.from_equirect(np.zeros((10, 12, 3)), 4)


def a_procedural_huge():
    diffenv.procedural_envmap(10**9)


def a_camera_width_zero():
    diffenv.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), width=0, height=8)


def a_load_scene_missing():
    diffenv.load_scene("/nonexistent/scene.json")


def a_scene_model_unknown():
    s = _api_scene()
    diffenv.Scene(s.camera, s.geometry, s.envmap, "velvet")


API_CASES = [
    ("fit init eta of 2", a_fit_init_eta_two, diffenv.InputError, ["init.eta"]),
    ("fit fixed eta of 2", a_fit_fixed_eta_two, diffenv.InputError, ["fixed.eta"]),
    ("fit mask all zero", a_fit_mask_zero, diffenv.InputError, ["mask"]),
    ("fit target shape", a_fit_target_shape, diffenv.InputError, ["8x6"]),
    ("render params string", a_render_params_string, diffenv.InputError, ["params.eta"]),
    ("render params unknown", a_render_params_unknown, diffenv.InputError, ["params", "bias"]),
    ("Sphere radius 1e308", a_sphere_radius_huge, diffenv.InputError, ["sphere.radius"]),
    ("Sphere centre NaN", a_sphere_center_nan, diffenv.InputError, ["sphere.center"]),
    ("equirect not 2:1", a_equirect_not_2to1, diffenv.InputError, ["2:1"]),
    ("procedural size 1e9", a_procedural_huge, diffenv.InputError, ["size"]),
    ("camera width 0", a_camera_width_zero, diffenv.InputError, ["camera.width"]),
    ("load_scene missing", a_load_scene_missing, diffenv.InputError, ["scene.json"]),
    ("Scene model unknown", a_scene_model_unknown, diffenv.InputError, ["scene.model", "velvet"]),
]


@pytest.mark.parametrize("call,exc,fragments", [pytest.param(c, e, f, id=i) for i, c, e, f in API_CASES])
def test_api_bad_input(call, exc, fragments):
    with pytest.raises(exc) as info:
        call()
    msg = str(info.value)
    print(msg)
    assert "\n" not in msg
    for frag in fragments:
        assert frag in msg, f"{frag!r} not named in {msg!r}"


def test_the_table_covers_at_least_60_classes():
    assert len(CLI_CASES) + len(API_CASES) >= 60
    assert len({i for i, *_ in CLI_CASES}) == len(CLI_CASES)
