"""Nuisance parameters (exposure and pose) and object masks: formulas, derivatives, recovery, errors.

Independent references: SciPy's rotation vectors for Rodrigues' formula, the mesh transform
written out in numpy, central finite differences in float64 for the derivatives, and fits on
images rendered at a known exposure and pose (noise-free: recovered to the solver's tolerance;
with noise: within 3 standard errors, each parameter).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import diffenv
import fitting
from diffenv import InputError
from fitting.masks import erode, object_mask
from fitting.nuisance import apply_pose, nuisance_spec, render_planes, rotation_matrix

DATA = Path(__file__).resolve().parent / "data"

ENV = diffenv.procedural_envmap(32)
EYES = [(0.0, 0.5, 4.0), (2.8, 0.8, 2.8)]


def cams(n=24):
    return [diffenv.Camera.look_at(eye=e, target=(0, 0, 0), up=(0, 1, 0), fov_y=38, width=n, height=n) for e in EYES]


@pytest.mark.parametrize("omega", [(0.3, -0.2, 0.5), (1e-5, 2e-5, -1e-5), (0.0, 0.0, 0.0), (0.0, 3.0, 0.0)])
def test_rotation_matrix_is_scipys_rotation_vector(omega):
    np.testing.assert_allclose(np.asarray(rotation_matrix(jnp.asarray(omega))), Rotation.from_rotvec(omega).as_matrix(), atol=1e-15)


def test_rotation_matrix_derivative_at_zero_matches_scipy_differences():
    """d R / d omega at 0 (the generators), against central differences of SciPy's rotations; finite
    in reverse mode too (no 0/0 at the origin)."""
    J = np.asarray(jax.jit(jax.jacfwd(rotation_matrix))(jnp.zeros(3)))
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (Rotation.from_rotvec(e).as_matrix() - Rotation.from_rotvec(-e).as_matrix()) / (2 * h)
        np.testing.assert_allclose(J[..., k], fd, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.jacrev(lambda w: rotation_matrix(w).sum()))(jnp.zeros(3)))))


def test_mesh_pose_is_the_documented_transform():
    mesh = diffenv.Mesh.from_file(DATA / "teapot_like.ply")
    scene = diffenv.Scene(cams()[0], mesh, ENV, "mirror")
    pose = {
        "geometry.translation": jnp.array([0.1, -0.2, 0.05]),
        "geometry.scale": jnp.array(1.3),
        "geometry.rotation": jnp.array([0.2, 0.1, -0.4]),
    }
    posed = apply_pose(scene, pose).geometry
    v = np.asarray(mesh.vertices)
    c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    R = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix()
    np.testing.assert_allclose(np.asarray(posed.vertices), c + 1.3 * (v - c) @ R.T + [0.1, -0.2, 0.05], atol=1e-13)
    np.testing.assert_allclose(np.asarray(posed.vertex_normals), np.asarray(mesh.vertex_normals) @ R.T, atol=1e-13)
    assert posed.faces is mesh.faces and posed.smooth == mesh.smooth and posed.watertight == mesh.watertight


def test_spec_names_and_starts_follow_the_geometry():
    assert set(nuisance_spec(diffenv.Sphere((1, 2, 3), 0.5))) == {"exposure", "geometry.center", "geometry.radius"}
    spec = nuisance_spec(diffenv.Torus((0, 1, 0), major=1.0, minor=0.3))
    assert set(spec) == {"exposure", "geometry.center", "geometry.major", "geometry.minor"}
    assert float(spec["geometry.minor"][1]) == pytest.approx(0.3)
    mesh = diffenv.Mesh.from_file(DATA / "teapot_like.ply")
    spec = nuisance_spec(mesh)
    assert set(spec) == {"exposure", "geometry.translation", "geometry.scale", "geometry.rotation"}
    np.testing.assert_array_equal(spec["geometry.rotation"][1], np.zeros(3))
    assert set(nuisance_spec(diffenv.Plane())) == {"exposure"}


def test_exposure_scales_each_channel():
    scene = diffenv.Scene(cams(8)[0], diffenv.Sphere(), ENV, "glass")
    gp = diffenv.geometry_pass(scene)
    base = eqx.filter_jit(diffenv.render_planes)(scene, diffenv.Glass(0.7), gp)
    got = eqx.filter_jit(render_planes)(scene, diffenv.Glass(0.7), {"exposure": jnp.array([0.5, 1.0, 2.0])}, gp, None)
    for c, g in enumerate((0.5, 1.0, 2.0)):
        np.testing.assert_allclose(np.asarray(got[c]), g * np.asarray(base[c]), rtol=1e-15)


@pytest.mark.parametrize(
    "geometry, name, value",
    [
        (diffenv.Sphere((0.0, 0.0, 0.0), 1.0), "geometry.radius", 1.0),
        pytest.param(diffenv.Sphere((0.0, 0.0, 0.0), 1.0), "geometry.center", (0.02, -0.01, 0.03), marks=pytest.mark.slow),
    ],
)
def test_pose_derivatives_match_central_differences(geometry, name, value):
    """Forward and reverse mode through the posed geometry pass and shading, against central FD (float64)."""
    scene = diffenv.Scene(cams(12)[1], geometry, ENV, "glass", edges="seamless")
    x0 = jnp.asarray(value, dtype=float)
    tangent = jnp.ones_like(x0) / np.sqrt(max(x0.size, 1))

    @jax.jit
    def f(x):
        return jnp.stack(render_planes(scene, diffenv.Glass(0.7), {name: x}, None, None)).sum() / 144

    h = 1e-6
    fd = (f(x0 + h * tangent) - f(x0 - h * tangent)) / (2 * h)
    jvp = jax.jit(lambda x, t: jax.jvp(f, (x,), (t,))[1])(x0, tangent)
    vjp = jnp.vdot(jax.jit(jax.grad(f))(x0), tangent)
    # Silhouette pixels jump under a finite step: the image sum is smooth only away from them,
    # so the agreement is that of FD over a few changed pixels (not 1e-8).
    assert np.isfinite(float(jvp)) and np.isfinite(float(vjp))
    np.testing.assert_allclose(float(jvp), float(vjp), rtol=1e-10)
    np.testing.assert_allclose(float(jvp), float(fd), rtol=2e-3, atol=1e-6)


@pytest.fixture(scope="module")
def posed_targets():
    """Targets of a glass sphere (eta 0.67) at exposure 0.8, radius 1.01, centre off by ~1%."""
    truth = {"eta": 0.67, "exposure": 0.8, "geometry.radius": 1.01, "geometry.center": np.array([0.01, -0.008, 0.005])}
    scenes = [diffenv.Scene(c, diffenv.Sphere((0, 0, 0), 1.0), ENV, "glass", edges="seamless") for c in cams()]
    nuis = {k: jnp.asarray(v) for k, v in truth.items() if k != "eta"}
    targets = [np.asarray(jnp.stack(render_planes(s, diffenv.Glass(0.67), nuis, None, None), axis=-1)) for s in scenes]
    return scenes, targets, truth


FREE = ["eta", "exposure", "geometry.radius", "geometry.center"]


def test_fit_recovers_exposure_and_pose(posed_targets):
    scenes, targets, truth = posed_targets
    res = fitting.fit(scenes, targets, free=FREE)
    assert res.result == "successful"
    assert float(res.params_dict["eta"]) == pytest.approx(truth["eta"], abs=1e-7)
    for k in FREE[1:]:
        np.testing.assert_allclose(res.nuisance[k]["value"], truth[k], atol=1e-7)
        assert np.all(np.isfinite(res.nuisance[k]["stderr"])) and not res.nuisance[k]["fixed"]
    data = res.to_json()
    assert set(data["nuisance"]) == set(FREE[1:]) and "exposure" not in data["params"] and "exposure" not in data["stderr"]
    assert res.labels == ["eta", "exposure", "geometry.radius", "geometry.center[0]", "geometry.center[1]", "geometry.center[2]"]
    assert "geometry.radius" in res.summary()
    # Without the nuisance parameters even the true material leaves a residual far above the fit's.
    plain = [np.asarray(eqx.filter_jit(diffenv.render)(s, diffenv.Glass(0.67))) for s in scenes]
    rmse_plain = np.sqrt(np.mean([(p - t) ** 2 for p, t in zip(plain, targets, strict=True)]))
    assert rmse_plain > 1e3 * max(res.rmse, 1e-12)


@pytest.mark.slow  # the exact-recovery nuisance fit stays in the default run
def test_noisy_fit_truth_within_three_standard_errors(posed_targets):
    scenes, targets, truth = posed_targets
    rng = np.random.default_rng(3)
    noisy = [t + rng.normal(0.0, 0.01, t.shape) for t in targets]
    res = fitting.fit(scenes, noisy, free=FREE, init={"eta": 0.7}, strategy="local", noise=0.01)
    eta, se = float(res.params_dict["eta"]), float(res.stderr["eta"])
    assert abs(eta - truth["eta"]) < 3 * se, (eta, se)
    for k in FREE[1:]:
        v, s = np.asarray(res.nuisance[k]["value"]), np.asarray(res.nuisance[k]["stderr"])
        assert np.all(np.abs(v - truth[k]) < 3 * s), (k, v, s)
    assert "model" not in res.flags  # the model explains the images to the noise


@pytest.mark.slow
def test_fixed_exposure_is_applied_and_reported(posed_targets):
    scenes, targets, truth = posed_targets
    res = fitting.fit(
        scenes, targets, free=["eta"], fixed={"exposure": 0.8, "geometry.radius": 1.01, "geometry.center": truth["geometry.center"]}
    )
    assert float(res.params_dict["eta"]) == pytest.approx(0.67, abs=1e-7)
    assert res.nuisance["exposure"] == {"value": 0.8, "stderr": 0.0, "fixed": True}


@pytest.mark.parametrize(
    "geometry, kwargs, field, fragment",
    [
        (diffenv.Sphere(), {"free": ["eta", "geometry.scale"]}, "free", "not a nuisance parameter of a sphere"),
        (diffenv.Sphere(), {"init": {"geometry.rotation": [0, 0, 0]}}, "init.geometry.rotation", "sphere"),
        (diffenv.Sphere(), {"free": ["eta", "exposure"], "init": {"exposure": [1, 1]}}, "init.exposure", "expected 1 or 3 values"),
        (diffenv.Sphere(), {"free": ["eta", "exposure"], "init": {"exposure": -1.0}}, "init.exposure", "outside"),
        (diffenv.Sphere(), {"fixed": {"geometry.radius": 0.0}}, "fixed.geometry.radius", "outside"),
        (diffenv.Plane(), {"free": ["eta", "geometry.center"]}, "free", "plane"),
    ],
)
def test_bad_nuisance_options_name_the_field(geometry, kwargs, field, fragment):
    scene = diffenv.Scene(cams(8)[0], geometry, ENV, "glass")
    with pytest.raises(InputError, match=fragment) as e:
        fitting.fit(scene, np.zeros((8, 8, 3)), **kwargs)
    assert e.value.field == field


def test_object_mask_is_the_eroded_full_coverage():
    cam = diffenv.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), up=(0, 1, 0), fov_y=38, width=40, height=40, spp=4)
    scene = diffenv.Scene(cam, diffenv.Sphere(), ENV, "glass")
    hits = np.asarray(diffenv.geometry_pass(scene).hits.mask)
    full = hits.all(axis=0)
    m = object_mask(scene)
    r = np.sqrt(full.sum() / np.pi)
    assert int(np.ceil(0.02 * r)) == 1  # the default margin at this size
    # Every kept pixel is a full-coverage pixel whose 4-neighbours are too; the ring is dropped.
    assert m.dtype == np.float64 and set(np.unique(m)) == {0.0, 1.0}
    kept = m > 0
    assert np.all(full[kept])
    inner = full & np.roll(full, 1, 0) & np.roll(full, -1, 0) & np.roll(full, 1, 1) & np.roll(full, -1, 1)
    np.testing.assert_array_equal(kept, inner)  # a radius-1 disk is the 4-neighbourhood
    assert not np.any(kept & ~hits.any(axis=0))
    np.testing.assert_array_equal(object_mask(scene, margin=0) > 0, full)
    with pytest.raises(InputError, match="object mask is empty") as e:
        object_mask(scene, margin=40)
    assert e.value.field == "masks"


def test_geometry_pass_compiles_one_program_and_the_fit_reuses_its_mask_pass(monkeypatch):
    """``diffenv.geometry_pass`` called outside a ``jit`` compiles one program (dispatched op by op
    it compiled one per operation: 73 for this view, 4.5 s of a photo fit's first call), keyed on
    the camera and geometry alone (another model compiles nothing), and equals its uncompiled
    ``pass_of``; ``Problem.build(masks="object")`` computes each view's pass once, for the mask
    and the fit, through ``fitting.masks.view_pass`` (which diffenv.exported can keep across
    processes), as does ``object_mask`` called alone (the command line's ``--mask object``)."""
    import jax.monitoring

    from diffenv import exported
    from diffenv.render import pass_of
    from fitting import masks, problem

    cam = diffenv.Camera.look_at(eye=(0, 0.3, 4), target=(0, 0, 0), up=(0, 1, 0), fov_y=38, width=29, height=13, spp=3)
    scene = diffenv.Scene(cam, diffenv.Sphere(), ENV, "glass")  # a shape no other test compiles
    compiles = []
    listener = lambda event, secs, **kw: compiles.append(event) if event == "/jax/core/compile/backend_compile_duration" else None  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        gp = diffenv.geometry_pass(scene)
        n_first = len(compiles)
        diffenv.geometry_pass(dataclasses.replace(scene, model="fresnel", filter="nearest"))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert n_first <= 1 and len(compiles) == n_first  # none where another test compiled this shape first
    plain = pass_of((scene.camera, scene.geometry))
    # Op by op against one fused program: XLA contracts multiply-adds there (measured 5e-15, a
    # few float64 ulps of these unit-scale points).
    np.testing.assert_allclose(np.asarray(gp.hits.position), np.asarray(plain.hits.position), rtol=0, atol=1e-13)
    np.testing.assert_array_equal(np.asarray(gp.hits.mask), np.asarray(plain.hits.mask))
    assert isinstance(masks._pass, exported._ExportedJit) and problem.view_pass is masks.view_pass
    calls = []
    real = masks.view_pass
    counting = lambda s: calls.append(s) or real(s)  # noqa: E731
    monkeypatch.setattr(problem, "view_pass", counting)
    monkeypatch.setattr(masks, "view_pass", counting)
    public = diffenv.geometry_pass
    monkeypatch.setattr(diffenv, "geometry_pass", lambda s: calls.append("public") or public(s))
    target = np.full((13, 29, 3), 0.5)
    p = fitting.Problem.build([scene, scene], [target, target], masks="object")
    assert len(calls) == 2 and "public" not in calls and all(np.any(np.asarray(w) > 0) for w in p.weights)
    object_mask(scene)
    assert len(calls) == 3 and calls[-1] is scene


def test_erode_by_a_disk():
    m = np.zeros((9, 9), bool)
    m[1:8, 1:8] = True
    np.testing.assert_array_equal(erode(m, 2), np.pad(np.ones((3, 3), bool), 3))
    assert erode(m, 0).sum() == 49


@pytest.mark.slow  # the API nuisance fit and the --free/--mask parsing (test_bad_input) stay in the default run
def test_cli_free_and_mask_object(tmp_path, capsys):
    """``diffenv fit --free eta,exposure --mask object``: the exposure is recovered and written under
    ``nuisance`` in result.json; the background (here deliberately wrong) is ignored."""
    import json

    from diffenv_cli.main import main

    scene = {
        "model": "glass",
        "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
        "envmap": {"procedural": "studio", "size": 32},
        "targets": {"encoding": "linear"},
        "cameras": [{"eye": [0, 0.5, 4], "target": [0, 0, 0], "fov_y": 38, "width": 20, "height": 20, "image": "view0.npy"}],
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    sf = diffenv.load_scene(tmp_path / "scene.json")
    img = 0.8 * np.asarray(eqx.filter_jit(diffenv.render)(sf.scene, diffenv.Glass(0.68)))
    obj = object_mask(sf.scene)
    img = np.where(obj[..., None] > 0, img, 0.3)  # a "photo" background the environment does not explain
    np.save(tmp_path / "view0.npy", img.astype(np.float32))
    assert main(["fit", str(tmp_path), "--free", "eta,exposure", "--mask", "object", "-q"]) == 0
    data = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert data["params"]["eta"] == pytest.approx(0.68, abs=1e-5)
    assert data["nuisance"]["exposure"]["value"] == pytest.approx(0.8, abs=1e-5) and data["nuisance"]["exposure"]["stderr"] > 0
    assert "exposure" in capsys.readouterr().out
    assert (tmp_path / "fit" / "fit_view0.png").is_file()


def test_cli_mask_object_computes_its_passes_under_the_fits_compile_options(tmp_path, monkeypatch):
    """``diffenv fit --mask object``: the object masks' geometry passes are computed inside the
    same ``compileopts.applied(...)`` as the fit's (``fitting.solve.kernel_fit``: here a sphere the
    kernel serves, so the options are on), so the fit's own pass of each view is the same program,
    not a second compilation (measured on the photo fit: 2.7 s of compiles -> 0.6 s). The test
    run's XLA_FLAGS leave ``COMPILER_OPTIONS`` empty (tests/conftest.py), so ``applied`` is
    recorded here rather than its effect."""
    import contextlib
    import json

    from diffenv import compileopts
    from diffenv_cli.main import main
    from fitting import masks, problem

    scene = {
        "model": "glass",
        "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
        "envmap": {"procedural": "studio", "size": 32},
        "targets": {"encoding": "linear"},
        "render": {"interfaces": 2},
        "cameras": [{"eye": [0, 0.4, 4], "target": [0, 0, 0], "fov_y": 38, "width": 19, "height": 11, "spp": 2, "image": "view0.npy"}],
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    np.save(tmp_path / "view0.npy", np.full((11, 19, 3), 0.4, np.float32))
    inside, states = [], []
    real_applied, real_pass = compileopts.applied, masks.view_pass

    @contextlib.contextmanager
    def applied(on=True):
        inside.append(bool(on))
        try:
            with real_applied(on):
                yield
        finally:
            inside.pop()

    recording = lambda where: lambda s: states.append((where, tuple(inside))) or real_pass(s)  # noqa: E731
    monkeypatch.setattr(compileopts, "applied", applied)
    monkeypatch.setattr(masks, "view_pass", recording("mask"))
    monkeypatch.setattr(problem, "view_pass", recording("fit"))
    assert main(["fit", str(tmp_path), "--mask", "object", "--strategy", "local", "--max-steps", "2", "-q", "--no-cache"]) == 0
    assert states[0][0] == "mask" and {w for w, _ in states[1:]} == {"fit"}, states
    assert all(ctx == (True,) for _, ctx in states), states
