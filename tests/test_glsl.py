"""GLSL parity: the exported programs, the viewer page, and its headless-Chromium snapshot against diffenv.render.

The parity tests need Chromium (``apt-get install chromium``; .ci/run installs it) and skip
cleanly without it. They render spheres (and a torus and a mesh) in WebGL2 (SwiftShader) at
64x64 over a 32^2 procedural cube map quantised to 8 bits exactly as the page uploads it, and
compare with ``diffenv.render(edges="seamless", filter="bilinear")`` (WebGL2 cube maps are always
filtered seamlessly): the 99th percentile of the per-pixel error (max over RGB), over the hit
mask eroded by 2 pixels, must be within 1/255. A page with one face uploaded upside down must
fail that comparison.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess

import equinox as eqx
import imageio.v3 as iio
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import diffenv
from diffenv.glsl import (
    VERSIONS,
    compile_check_html,
    export_glsl,
    float_literal,
    fragment_program,
    raycast_program,
    vertex_program,
    viewer_html,
    viewer_params,
)
from diffenv_cli import browser
from diffenv_cli.main import main

S = 64  # snapshot size
TOL = 1.0  # in 1/255 units


# ------------------------------------------------------------------------------------------------
# fixtures and helpers
# ------------------------------------------------------------------------------------------------
def env8(size=32, kind="studio"):
    """A procedural cube map quantised to 8 bits exactly as the viewer uploads it."""
    faces = np.asarray(diffenv.procedural_envmap(size, kind).faces, np.float64)
    return diffenv.CubeMap.from_faces(np.round(np.clip(faces, 0, 1) * 255) / 255)


def camera(w=S, h=S, eye=(0.3, 0.6, 3.2)):
    return diffenv.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 40, w, h)


def scene_for(model, geometry=None, cam=None, env=None, **kw):
    geometry = diffenv.Sphere((0.05, -0.02, 0.0), 1.0) if geometry is None else geometry
    return diffenv.Scene(cam or camera(), geometry, env or ENV, model, edges="seamless", filter="bilinear", **kw)


ENV = env8()
FRESNEL = diffenv.Fresnel(0.66, 0.08, 0.85, 2.2)
ALTS = {
    "dispersion": diffenv.Dispersion((0.62, 0.66, 0.70), 0.08, 0.85, 2.2),
    "glossy": diffenv.Glossy(0.35, 0.05, (0.7, 0.25, 0.2), 0.5, 40.0),
}
LIGHTS = (diffenv.Light((1.0, 1.0, 0.6)), diffenv.Light((2.0, 2.0, 3.0), (0.5, 0.5, 0.4), "point"))
PARITY_MODELS = ("mirror", "glass", "fresnel", "dispersion", "glossy")
render = eqx.filter_jit(diffenv.render)
geometry_pass = eqx.filter_jit(diffenv.geometry_pass)


def errors(img_u8, ref):
    """Per-pixel error in 1/255 units (max over RGB); the reference is clipped as the framebuffer clamps."""
    return np.abs(np.asarray(img_u8, np.float64) / 255.0 - np.clip(np.asarray(ref, np.float64), 0, 1)).max(axis=-1) * 255.0


def interior(scene, iterations=2):
    hit = np.asarray(geometry_pass(scene).hits.mask[0])
    return binary_erosion(hit, iterations=iterations), binary_erosion(~hit, iterations=iterations)


def p99(err, mask):
    assert mask.sum() > 100, "too few pixels to compare"
    return float(np.percentile(err[mask], 99))


# ------------------------------------------------------------------------------------------------
# export: files and values (no browser)
# ------------------------------------------------------------------------------------------------
def test_float_literals():
    assert float_literal(2) == "2.0"
    assert float_literal(0.5) == "0.5"
    assert float_literal(-1e-7) == "-1.0e-7"
    assert float_literal(1.5e12) == "1.5e12"
    assert float_literal(0.123456789123) == "0.123456789"
    with pytest.raises(diffenv.InputError):
        float_literal(float("nan"))


def test_export_writes_shaders_with_the_values():
    sc = scene_for("fresnel", lights=LIGHTS)
    p = diffenv.Fresnel(0.6543, 0.0812, 0.913, 2.37)
    files = export_glsl(sc, p, stderr={"eta": 0.0012, "bias": 0.003, "scale": 0.01, "power": 0.05}, source="x/result.json")
    names = {"environment.vert", "raycast.vert", "raycast.frag"} | {
        f"{m}.frag" for m in ("mirror", "glass", "fresnel", "dispersion", "glossy", "dielectric")
    }
    for ver in VERSIONS:
        assert {k.split("/", 1)[1] for k in files if k.startswith(ver + "/")} == names
    assert {"README.md", "params.json"} <= set(files)
    assert sorted(k for k in files if k.startswith("envmap/")) == sorted(f"envmap/{n}.png" for n in diffenv.FACE_NAMES)
    for k, src in files.items():
        if not k.endswith((".vert", ".frag")):
            continue
        first = src.splitlines()[0]
        assert first == ("#version 300 es" if k.startswith("glsl300es") else "#version 330 core"), k
        assert src.count("{") == src.count("}") and src.count("(") == src.count(")"), k
        assert "void main()" in src
        # GLSL ES 3.00 / 3.30 core: no GLSL 1.x built-ins
        assert not re.search(r"\b(gl_FragColor|textureCube|varying|attribute|ftransform)\b", src), k
    es, gl = files["glsl300es/fresnel.frag"], files["glsl330/fresnel.frag"]
    for name, v in (("eta_ratio", "0.6543"), ("fresnel_bias", "0.0812"), ("fresnel_scale", "0.913"), ("fresnel_power", "2.37")):
        assert re.search(rf"const float {name} = {re.escape(v)};", es), name
        assert re.search(rf"uniform float {name} = {re.escape(v)};", gl), name
        assert re.search(rf"#ifdef DIFFENV_UNIFORMS[^#]*uniform float {name};", es), name
    assert "+- 0.0012" in es  # the standard error is noted next to the fitted value
    assert "refract(I, N, eta)" in es and "reflect(eye_to_point, n)" in es
    assert "pow(base, power)" in es
    # dispersion: the RGB eta is derived (one per channel) and the per-channel lookups are there
    d = files["glsl300es/dispersion.frag"]
    assert "const vec3 eta_ratio = vec3(0.6543, 0.6543, 0.6543);" in d
    assert ".r," in d and ".g," in d and ".b);" in d
    # glossy: the scene's lights are written in
    g = files["glsl330/glossy.frag"]
    assert "NUM_LIGHTS = 2" in g and "vec4(2.0, 2.0, 3.0, 1.0)" in g
    # the ray caster holds the scene camera and geometry
    rc = files["glsl330/raycast.frag"]
    assert "SPHERE_RADIUS = 1.0" in rc and "uniform int model = 3;" in rc
    pj = json.loads(files["params.json"])
    assert pj["model"] == "fresnel" and pj["params"]["eta"] == pytest.approx(0.6543)
    assert pj["uniforms"]["fresnel"]["fresnel_power"] == pytest.approx(2.37)
    assert "0.6543" in files["README.md"] and "UNPACK_FLIP_Y_WEBGL, false" in files["README.md"]


def test_export_dispersion_vec3_and_tir_black():
    sc = scene_for("dispersion", tir="black")
    src = fragment_program("dispersion", diffenv.Dispersion((0.61, 0.65, 0.69)), version="glsl330", tir="black")
    assert "uniform vec3 eta_ratio = vec3(0.61, 0.65, 0.69);" in src
    assert "return vec3(0.0);" in src  # the TIR policy "black"
    files = export_glsl(sc, diffenv.Dispersion((0.61, 0.65, 0.69)), envmap=False)
    assert not any(k.startswith("envmap/") for k in files)
    assert "uniform bool tir_black = true;" in files["glsl330/raycast.frag"]


def test_glslang_validates_both_dialects(tmp_path):
    exe = shutil.which("glslangValidator")
    if exe is None:
        pytest.skip("glslangValidator not installed (apt-get install glslang-tools)")
    torus = diffenv.Torus((0, 0, 0), (0.2, 1, 0.1), 0.9, 0.35)
    for geo in (None, torus):
        files = export_glsl(scene_for("dispersion", geometry=geo, lights=LIGHTS), ALTS["dispersion"], envmap=False)
        for k, src in files.items():
            if k.endswith((".vert", ".frag")):
                for define in ("", "#define DIFFENV_UNIFORMS\n"):
                    f = tmp_path / k.replace("/", "_")
                    f.write_text(src.replace("\n", "\n" + define, 1))
                    r = subprocess.run([exe, str(f)], capture_output=True, text=True)
                    assert r.returncode == 0, f"{k} {define!r}: {r.stdout[-800:]}"


def test_viewer_params_derivation():
    pbm = viewer_params("dispersion", diffenv.Dispersion((0.6, 0.66, 0.72), 0.1, 0.8, 3.0))
    assert set(pbm) == {"skybox", "mirror", "glass", "fresnel", "dispersion", "glossy", "dielectric"}
    assert float(pbm["glass"].eta) == pytest.approx(0.66)
    assert float(pbm["fresnel"].power) == pytest.approx(3.0)
    pbm = viewer_params("glass", {"eta": 0.7}, {"fresnel": {"eta": 0.5}})
    assert np.allclose(pbm["dispersion"].eta, 0.7) and float(pbm["fresnel"].eta) == 0.5


def test_viewer_page_is_self_contained_and_uploads_faces_unflipped():
    sc = scene_for("fresnel")
    page = viewer_html(sc, FRESNEL, stderr={"eta": 0.01}, source="scene.json")
    assert page.startswith("<!doctype html>") and "webgl2" in page
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", page)  # nothing external
    cfg = json.loads(re.search(r"const CFG = (\{.*?\});\n", page, re.S).group(1))
    assert cfg["flip_face"] == -1 and cfg["filter"] == "LINEAR" and cfg["snapshot"] is None
    assert "gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, i === CFG.flip_face)" in page
    assert "gl.TEXTURE_CUBE_MAP_POSITIVE_X + i" in page and page.count("CLAMP_TO_EDGE") == 3
    want = np.round(np.clip(np.asarray(sc.envmap.faces), 0, 1) * 255).astype(np.uint8)
    urls = re.findall(r'<img id="face(\d)" alt="[^"]*" src="([^"]*)">', page)
    assert [int(i) for i, _ in urls] == list(range(6))
    for i, url in [(int(i), u) for i, u in urls]:
        assert url.startswith("data:image/png;base64,")
        img = iio.imread(base64.b64decode(url.split(",", 1)[1]), extension=".png")
        assert img.dtype == np.uint8 and np.array_equal(img[..., :3], want[i]), i  # top row first, no flips
    for m in ("mirror", "glass", "fresnel", "dispersion"):
        assert f'"{m}"' in page


def test_viewer_errors():
    import trimesh

    mesh = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(1, 1.0), backend="jax")
    with pytest.raises(diffenv.InputError, match="one interface"):
        viewer_html(scene_for("glass", geometry=mesh, interfaces=2), None)
    with pytest.raises(diffenv.InputError, match="unknown model"):
        viewer_html(scene_for("glass"), None, snapshot=["nope"])
    with pytest.raises(diffenv.InputError, match="face index"):
        viewer_html(scene_for("glass"), None, flip_face=6)
    # meshes have no ray-casting program, but the lecture's programs are exported
    files = export_glsl(scene_for("glass", geometry=mesh), None, envmap=False)
    assert "glsl300es/glass.frag" in files and "glsl300es/raycast.frag" not in files


# ------------------------------------------------------------------------------------------------
# CLI (no browser)
# ------------------------------------------------------------------------------------------------
SCENE_JSON = {
    "model": "fresnel",
    "params": {"eta": 0.67, "bias": 0.1, "scale": 0.9, "power": 2.0},
    "camera": {"eye": [0.3, 0.6, 3.2], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 40, "width": 48, "height": 32},
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1},
    "envmap": {"procedural": "studio", "size": 16},
    "render": {"filter": "bilinear", "edges": "seamless"},
}


@pytest.fixture
def fit_folder(tmp_path):
    folder = tmp_path / "fit_folder"
    (folder / "fit").mkdir(parents=True)
    (folder / "scene.json").write_text(json.dumps(SCENE_JSON))
    result = {
        "model": "dispersion",
        "params": {"eta": [0.6412345678912, 0.65, 0.66], "bias": 0.11, "scale": 0.88, "power": 2.5},
        "stderr": {"eta": [0.001, 0.002, 0.003], "bias": 0.01, "scale": 0.02, "power": None},
        "rmse": 0.001,
    }
    (folder / "fit" / "result.json").write_text(json.dumps(result))
    return folder


def test_cli_export_glsl_from_result(fit_folder, tmp_path, capsys):
    out = tmp_path / "glsl"
    assert main(["export-glsl", str(fit_folder / "fit" / "result.json"), "-o", str(out), "-q"]) == 0
    es = (out / "glsl300es" / "dispersion.frag").read_text()
    # the fitted float64 value is written with 9 significant digits (float32 round trip)
    assert "const vec3 eta_ratio = vec3(0.641234568, 0.65, 0.66);" in es
    assert "+- (0.001, 0.002, 0.003)" in es
    gl = (out / "glsl330" / "fresnel.frag").read_text()
    assert "uniform float eta_ratio = 0.650411523;" in gl  # fresnel takes the mean of the fitted RGB eta
    assert "uniform int model = 4;" in (out / "glsl330" / "raycast.frag").read_text()
    assert (out / "README.md").is_file() and (out / "envmap" / "posx.png").is_file()
    # refuses to overwrite: one line, non-zero exit
    capsys.readouterr()
    assert main(["export-glsl", str(fit_folder / "fit" / "result.json"), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--force" in err
    assert main(["export-glsl", str(fit_folder / "fit" / "result.json"), "-o", str(out), "--force", "-q"]) == 0


def test_cli_result_needs_its_scene(fit_folder, tmp_path, capsys):
    lone = tmp_path / "lone" / "result.json"
    lone.parent.mkdir()
    lone.write_text((fit_folder / "fit" / "result.json").read_text())
    assert main(["export-glsl", str(lone), "-o", str(tmp_path / "a")]) == 2
    assert "--scene" in capsys.readouterr().err
    assert main(["export-glsl", str(lone), "--scene", str(fit_folder / "scene.json"), "-o", str(tmp_path / "a"), "-q"]) == 0
    bad = tmp_path / "bad.json"
    bad.write_text('{"hello": 1}')
    assert main(["view", str(bad), "-o", str(tmp_path / "p.html")]) == 2
    assert "neither a scene file" in capsys.readouterr().err


def test_cli_view_page(fit_folder, tmp_path, capsys):
    page = tmp_path / "page.html"
    assert main(["view", str(fit_folder / "scene.json"), "-o", str(page), "-q"]) == 0
    text = page.read_text()
    assert text.count("data:image/png;base64,") == 6 and "webgl2" in text
    assert main(["view", str(fit_folder / "scene.json"), "-o", str(page)]) == 2  # no overwrite
    assert main(["view", str(fit_folder / "scene.json")]) == 2  # nothing to write
    assert capsys.readouterr().err.count("\n") == 2


# ------------------------------------------------------------------------------------------------
# Chromium: WebGL2 compile checks and parity
# ------------------------------------------------------------------------------------------------
def test_webgl2_compiles_exported_programs(chromium):
    sc = scene_for("fresnel", lights=LIGHTS)
    files = export_glsl(sc, FRESNEL, envmap=False)
    vert = files["glsl300es/environment.vert"]
    progs = {m: (vert, files[f"glsl300es/{m}.frag"]) for m in ("mirror", "glass", "fresnel", "dispersion", "glossy")}
    progs["raycast"] = (files["glsl300es/raycast.vert"], files["glsl300es/raycast.frag"])
    torus = scene_for("glass", geometry=diffenv.Torus((0, 0, 0), (0, 1, 0), 0.9, 0.35))
    progs["raycast_torus"] = raycast_program(torus, None)
    for k in list(progs):
        v, f = progs[k]
        progs[k + "+uniforms"] = (v, f.replace("#version 300 es\n", "#version 300 es\n#define DIFFENV_UNIFORMS\n", 1))
    progs["broken"] = (vertex_program(), "#version 300 es\nvoid main() { nope; }\n")
    res = browser.run_page(compile_check_html(progs))["programs"]
    assert res.pop("broken")["ok"] is False  # the check itself can fail
    bad = {k: v["log"] for k, v in res.items() if not v["ok"]}
    assert not bad


@pytest.fixture(scope="module")
def sphere_snapshots(chromium):
    """One page, one Chromium launch: all parity models on one sphere scene."""
    sc = scene_for("fresnel", lights=LIGHTS)
    page = viewer_html(sc, FRESNEL, alternatives=ALTS, snapshot=list(PARITY_MODELS))
    return sc, browser.snapshot_images(page)


@pytest.mark.parametrize("model", PARITY_MODELS)
def test_parity_sphere(sphere_snapshots, model):
    sc, imgs = sphere_snapshots
    pbm = viewer_params("fresnel", FRESNEL, ALTS)
    ref = render(scene_for(model, lights=LIGHTS), pbm[model])
    img = imgs[model]
    assert img.shape == (S, S, 3) and img.dtype == np.uint8
    err = errors(img, ref)
    hit, miss = interior(sc)
    assert p99(err, hit) <= TOL, f"{model}: p99 {p99(err, hit):.3f}/255 on the object"
    assert p99(err, miss) <= TOL, f"{model}: p99 {p99(err, miss):.3f}/255 on the background"


def test_control_flipped_face_fails(chromium):
    """The same page with face +Y uploaded upside down must fail the comparison (so the test can fail)."""
    sc = scene_for("mirror")
    imgs = browser.snapshot_images(viewer_html(sc, None, snapshot=["mirror"], flip_face=2))
    err = errors(imgs["mirror"], render(sc, None))
    hit, _ = interior(sc)
    assert p99(err, hit) > 10 * TOL


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(("glass", dict(), diffenv.Glass(1.25)), id="glass-tir-reflect"),
        pytest.param(("glass", dict(tir="black"), diffenv.Glass(1.25)), id="glass-tir-black"),
        pytest.param(("fresnel", dict(interfaces=2, exit="fresnel"), FRESNEL), id="fresnel-2-interfaces"),
        pytest.param(("mirror", dict(geometry="torus"), None), id="mirror-torus"),
        # slow: JAX takes ~30 s to compile diffenv's torus with two interfaces (Chromium takes ~2 s)
        pytest.param(
            ("dispersion", dict(interfaces=2, geometry="torus"), ALTS["dispersion"]),
            id="dispersion-torus-2-interfaces",
            marks=pytest.mark.slow,
        ),
        pytest.param(("fresnel", dict(geometry="mesh"), FRESNEL), id="fresnel-mesh"),
        pytest.param(("glass", dict(eye=(0.1, 0.2, 0.3)), diffenv.Glass(0.67)), id="glass-from-inside"),
    ],
)
def test_parity_more(chromium, case):
    import trimesh

    model, kw, params = case
    kw = dict(kw)
    geo = kw.pop("geometry", None)
    if geo == "torus":
        geo = diffenv.Torus((0, 0, 0), (0.2, 1, 0.1), 0.9, 0.35)
    elif geo == "mesh":
        geo = diffenv.Mesh.from_trimesh(trimesh.creation.icosphere(3, 1.0), smooth=True)
    cam = camera(eye=kw.pop("eye")) if "eye" in kw else None
    sc = scene_for(model, geometry=geo, cam=cam, **kw)
    img = browser.snapshot_images(viewer_html(sc, params, snapshot=True))[model]
    err = errors(img, render(sc, params))
    hit, _ = interior(sc)
    assert p99(err, hit) <= TOL, f"p99 {p99(err, hit):.3f}/255"


def test_cli_snapshot_matches_render(chromium, fit_folder, tmp_path):
    out = tmp_path / "snap.png"
    assert main(["view", str(fit_folder / "fit" / "result.json"), "--snapshot", str(out), "--size", "40x30", "-q"]) == 0
    img = iio.imread(out)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8
    sf = diffenv.load_scene(fit_folder / "scene.json", width=40, height=30)
    res = json.loads((fit_folder / "fit" / "result.json").read_text())
    sc = sf.scene
    q = diffenv.CubeMap.from_faces(np.round(np.clip(np.asarray(sc.envmap.faces), 0, 1) * 255) / 255)  # as uploaded
    sc = diffenv.Scene(sc.camera, sc.geometry, q, "dispersion", edges="seamless")
    err = errors(img, render(sc, res["params"]))
    hit, miss = interior(sc)
    assert p99(err, hit) <= TOL and p99(err, miss) <= TOL


# ------------------------------------------------------------------------------------------------
# CLI bad input (no browser): one line, exit 2, checked before the work, nothing left behind
# ------------------------------------------------------------------------------------------------
def _err_line(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _tree(d):
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def _result(fit_folder, **changes):
    res = json.loads((fit_folder / "fit" / "result.json").read_text())
    res.update(changes)
    return json.dumps(res)


@pytest.mark.parametrize(
    "content,fragments",
    [
        ("", ["result.json: empty file"]),
        ("{nope", ["result.json: invalid JSON at line 1 column 2"]),
        ("[1, 2]", ["result.json: expected a JSON object", "got an array"]),
        ('"text"', ["got a string"]),
        (lambda f: _result(f, model="velvet"), ["result.json: model: expected one of", 'got "velvet"']),
        (lambda f: _result(f, model=3), ["result.json: model:", "got 3"]),
        (lambda f: _result(f, params={"eta": [0.6, 0.7]}), ["result.json: params.eta: expected", "got 2 numbers"]),
        (lambda f: _result(f, params={"eta": 0.6, "roughness": 1}), ["result.json: params:", "roughness"]),
        (lambda f: _result(f, params=[0.6]), ["result.json: params: expected an object"]),
        (lambda f: _result(f, stderr=[0.1]), ["result.json: stderr: expected an object", "got an array"]),
    ],
    ids=[
        "empty",
        "not-json",
        "array",
        "string",
        "unknown-model",
        "model-not-a-string",
        "params-shape",
        "params-unknown",
        "params-not-object",
        "stderr-array",
    ],
)
@pytest.mark.parametrize("command", ["export-glsl", "view"])
def test_cli_bad_result_files(fit_folder, tmp_path, capsys, monkeypatch, command, content, fragments):
    res = fit_folder / "fit" / "result.json"
    res.write_text(content(fit_folder) if callable(content) else content)
    before = _tree(tmp_path)
    # The result's own fields are checked before its scene is loaded.
    monkeypatch.setattr(diffenv, "load_scene", lambda *a, **k: pytest.fail("the scene was loaded before the result was checked"))
    out = tmp_path / ("out" if command == "export-glsl" else "page.html")
    assert main([command, str(res), "-o", str(out)]) == 2
    line = _err_line(capsys)
    assert line.startswith(f"diffenv {command}: error: ") and all(f in line for f in fragments), line
    assert _tree(tmp_path) == before


def test_cli_result_scene_is_a_folder_or_missing(fit_folder, tmp_path, capsys):
    res = fit_folder / "fit" / "result.json"
    assert main(["view", str(res), "--scene", str(tmp_path), "-o", str(tmp_path / "p.html")]) == 2
    assert "is a folder, expected a scene JSON file" in _err_line(capsys)
    assert main(["view", str(res), "--scene", str(tmp_path / "nope.json"), "-o", str(tmp_path / "p.html")]) == 2
    assert "nope.json: not found" in _err_line(capsys)
    assert main(["view", str(fit_folder / "scene.json"), "--camera", "2", "-o", str(tmp_path / "p.html")]) == 2
    assert "--camera: expected a camera index from 0 to 0 (the scene has 1 camera), got 2" in _err_line(capsys)
    assert list(tmp_path.iterdir()) == [fit_folder]


@pytest.mark.parametrize(
    "argv,fragments",
    [
        (["-o", "{t}/p.txt"], ["p.txt: -o/--output: unsupported output format '.txt' (expected .html, .htm)"]),
        (["-o", "{t}/old.html"], ["old.html: exists (use --force"]),
        (["-o", "{t}/nodir/p.html"], ["folder", "nodir", "does not exist"]),
        (["-o", "{t}/afile/p.html"], ["afile is a file, not a folder"]),
        (["--snapshot", "{t}/s.jpg"], ["s.jpg: --snapshot: expected a .png path, got '.jpg'"]),
        (["--snapshot", "{t}/old.png"], ["old.png: exists"]),
        ([], ["nothing to write: give -o PAGE.html, --snapshot OUT.png, or both"]),
    ],
    ids=["page-suffix", "page-exists", "page-no-parent", "page-parent-file", "snapshot-suffix", "snapshot-exists", "no-output"],
)
def test_cli_view_checks_outputs_before_loading(fit_folder, tmp_path, capsys, monkeypatch, argv, fragments):
    t = tmp_path / "t"
    t.mkdir()
    (t / "old.html").write_text("keep")
    (t / "old.png").write_bytes(b"keep")
    (t / "afile").write_text("x")
    before = _tree(t)
    monkeypatch.setattr(diffenv, "load_scene", lambda *a, **k: pytest.fail("the scene was loaded before the outputs were checked"))
    assert main(["view", str(fit_folder / "scene.json"), *[a.format(t=t) for a in argv]]) == 2
    line = _err_line(capsys)
    assert all(f in line for f in fragments), line
    assert _tree(t) == before


def test_cli_snapshot_without_chromium_is_one_line_and_writes_nothing(fit_folder, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DIFFENV_CHROMIUM", str(tmp_path / "no-such-chromium"))
    page, snap = tmp_path / "p.html", tmp_path / "s.png"
    assert main(["view", str(fit_folder / "scene.json"), "-o", str(page), "--snapshot", str(snap)]) == 2
    line = _err_line(capsys)
    assert line.startswith("diffenv view: error: --snapshot: Chromium not found") and "no-such-chromium" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit_folder"]  # not even the page


def test_cli_failed_snapshot_leaves_no_page(fit_folder, tmp_path, capsys, monkeypatch):
    from diffenv_cli import browser as b

    monkeypatch.setattr(b, "require_chromium", lambda: "chromium")
    monkeypatch.setattr(b, "snapshot_images", lambda *a, **k: (_ for _ in ()).throw(b.ChromiumError("Chromium did not finish within 1 s")))
    page, snap = tmp_path / "p.html", tmp_path / "s.png"
    assert main(["view", str(fit_folder / "scene.json"), "-o", str(page), "--snapshot", str(snap), "--timeout", "1"]) == 2
    assert _err_line(capsys) == "diffenv view: error: --snapshot: Chromium did not finish within 1 s"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit_folder"]


@pytest.mark.parametrize(
    "output,fragments",
    [
        ("afile", ["afile: is a file, expected a folder"]),
        ("full", ["full: exists and is not empty (use --force"]),
        ("nodir/out", ["nodir/out: folder", "does not exist"]),
        ("afile/out", ["a file stands where its folder", "afile"]),
    ],
    ids=["a-file", "not-empty", "no-parent", "parent-is-a-file"],
)
def test_cli_export_checks_the_folder_before_loading(fit_folder, tmp_path, capsys, monkeypatch, output, fragments):
    t = tmp_path / "t"
    (t / "full").mkdir(parents=True)
    (t / "full" / "keep.txt").write_text("keep")
    (t / "afile").write_text("x")
    before = _tree(t)
    monkeypatch.setattr(diffenv, "load_scene", lambda *a, **k: pytest.fail("the scene was loaded before the folder was checked"))
    assert main(["export-glsl", str(fit_folder / "scene.json"), "-o", str(t / output)]) == 2
    line = _err_line(capsys)
    assert all(f in line for f in fragments), line
    assert _tree(t) == before


def test_cli_export_interrupted_leaves_no_partial_folder(fit_folder, tmp_path, capsys, monkeypatch):
    import diffenv.images

    real, calls = diffenv.images.write_bytes_atomic, []

    def interrupt_on_the_third(path, data, **kw):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        real(path, data, **kw)

    monkeypatch.setattr(diffenv.images, "write_bytes_atomic", interrupt_on_the_third)
    assert main(["export-glsl", str(fit_folder / "scene.json"), "-o", str(tmp_path / "out"), "--no-envmap"]) == 130
    assert _err_line(capsys) == "diffenv export-glsl: interrupted"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit_folder"]  # no out/, no temporary folder
    monkeypatch.undo()
    assert main(["export-glsl", str(fit_folder / "scene.json"), "-o", str(tmp_path / "out"), "--no-envmap", "-q"]) == 0
    assert (tmp_path / "out" / "README.md").is_file() and (tmp_path / "out").stat().st_mode & 0o777 == 0o777 & ~_umask()


def _umask():
    import os

    m = os.umask(0)
    os.umask(m)
    return m
