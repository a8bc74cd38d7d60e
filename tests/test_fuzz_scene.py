"""Fuzzing scene files: random deletions, type swaps, out-of-range numbers and unknown keys.

Whatever the file holds, loading it either succeeds or raises :class:`diffenv.InputError` (which
the CLI prints as one line with exit code 2): any other exception would reach a user as a
traceback. A file the loader accepts must also validate against the published JSON Schema
(docs/scene.schema.json), so that an editor never flags a file diffenv reads. The default run
tries a few dozen mutated files; ``-m slow`` runs a long campaign.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import jsonschema
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import diffenv

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "docs" / "scene.schema.json").read_text())
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)

BASE = {
    "model": "fresnel",
    "params": {"eta": 0.67, "bias": 0.1, "scale": 0.9, "power": 2.0},
    "geometry": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0},
    "envmap": {"procedural": "studio", "size": 8},
    "render": {"filter": "bilinear", "edges": "seamless", "tir": "reflect", "interfaces": 1},
    "cameras": [
        {"eye": [0, 0.5, 4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 38, "width": 8, "height": 8, "spp": 1},
        {"eye": [2.8, 0.8, 2.8], "target": [0, 0, 0], "fov_y": 38, "width": 6, "height": 4},
    ],
    "lights": [{"type": "directional", "direction": [1, 1, 1], "color": [1, 1, 1]}],
}
OTHER_GEOMETRY = [
    {"type": "torus", "center": [0, 0, 0], "axis": [0, 1, 0], "major": 1.0, "minor": 0.3},
    {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "extent": 3.0},
]
# Values a careless or hostile file may hold where something else is expected.
ODD_VALUES = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2**31,
    10**9,
    1e-320,
    1e308,
    -1e308,
    math.nan,
    0.5,
    "",
    "x",
    "0.6",
    [],
    [1],
    [1, 2],
    [1, 2, 3, 4],
    ["a", "b", "c"],
    [[1, 2, 3]],
    {},
    {"a": 1},
]


def _paths(node, prefix=()):
    """Every (container, key) position in the JSON tree."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


def _parent(tree, path):
    for k in path[:-1]:
        tree = tree[k]
    return tree


@st.composite
def mutated_scenes(draw):
    scene = copy.deepcopy(BASE)
    if draw(st.booleans()):
        scene["geometry"] = copy.deepcopy(draw(st.sampled_from(OTHER_GEOMETRY)))
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(scene)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _parent(scene, path), path[-1]
        op = draw(st.sampled_from(["delete", "swap", "scale", "unknown"]))
        if op == "delete":
            del parent[key]
        elif op == "swap":
            parent[key] = copy.deepcopy(draw(st.sampled_from(ODD_VALUES)))
        elif op == "scale":
            v = parent[key]
            factor = draw(st.sampled_from([-1.0, 0.0, 1e-9, 1e9, 1e300]))
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                parent[key] = v * factor
            elif isinstance(v, list):
                parent[key] = [x * factor if isinstance(x, (int, float)) and not isinstance(x, bool) else x for x in v]
        else:
            target = parent if isinstance(parent, dict) else scene
            key = draw(st.sampled_from(["colour", "Model", "eta", "size", "__proto__"]))
            target[key] = copy.deepcopy(draw(st.sampled_from(ODD_VALUES)))
    return scene


def _load(tmp_path, scene):
    path = tmp_path / "scene.json"
    # allow_nan: Python's json writes NaN literals, which its reader (and so diffenv) accepts.
    path.write_text(json.dumps(scene, allow_nan=True))
    try:
        diffenv.load_scene(path)
    except diffenv.InputError as e:
        msg = str(e)
        assert "\n" not in msg, msg
        assert str(path) in msg or "scene.json" in msg, f"the error does not name the file: {msg}"
        return
    errors = [f"{list(e.absolute_path)}: {e.message}" for e in VALIDATOR.iter_errors(json.loads(path.read_text()))]
    assert not errors, f"load_scene accepts a file the schema rejects: {errors}"


# derandomize: the default run tries the same files every time (a failure is reproducible);
# the long campaign explores fresh ones.
QUIET = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]


@settings(deadline=None, suppress_health_check=QUIET, derandomize=True, database=None, max_examples=60)
@given(scene=mutated_scenes())
def test_mutated_scene_files_load_or_fail_in_one_line(tmp_path, scene):
    _load(tmp_path, scene)


@pytest.mark.slow
@settings(deadline=None, suppress_health_check=QUIET, max_examples=3000)
@given(scene=mutated_scenes())
def test_mutated_scene_files_long_campaign(tmp_path, scene):
    _load(tmp_path, scene)


def test_the_schema_is_valid_and_the_shipped_scenes_follow_it():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    files = sorted((ROOT / "data" / "synthetic").glob("*/scene.json")) + sorted((ROOT / "examples").glob("*.json"))
    assert len(files) >= 5
    for f in files + [None]:
        obj = BASE if f is None else json.loads(f.read_text())
        errors = [f"{list(e.absolute_path)}: {e.message}" for e in VALIDATOR.iter_errors(obj)]
        assert not errors, (f, errors)


def test_the_schema_rejects_what_the_loader_rejects_by_type():
    for bad in ({**BASE, "model": "velvet"}, {**BASE, "colour": 1}, {**BASE, "camera": BASE["cameras"][0]}, {**BASE, "cameras": []}):
        assert list(VALIDATOR.iter_errors(bad)), bad


def test_the_base_scene_loads(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(BASE))
    sf = diffenv.load_scene(path)
    assert len(sf.scenes) == 2 and sf.model == "fresnel"
