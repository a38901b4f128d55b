"""Property-based tests of the input parsers: whatever the file holds, the result is a valid
object or one :class:`InputError` line, never another exception."""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cf2loc_jax.core import configlib
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.models import experiment
from cf2loc_jax.data import layouts, writer
from cf2loc_jax.core.errors import InputError

SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Numbers as hostile files hold them: NaN, infinities, huge, tiny, negative, integers, bools.
numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-320, 0.0, -0.0, 2 ** 63, 10 ** 30]),
    st.integers(min_value=-10 ** 20, max_value=10 ** 20),
    st.booleans(),
)
json_leaves = st.one_of(numbers, st.none(), st.text(max_size=8))
garbage = st.recursive(json_leaves, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)), max_leaves=20)

VALID_PLAN = {
    "resolution": 0.05,
    "walls": [[[0.2, 0.2], [1.0, 0.2]], [[1.8, 0.2], [3.0, 0.2]], [[3.0, 0.2], [3.0, 2.5]], [[3.0, 2.5], [0.2, 2.5]],
              [[0.2, 2.5], [0.2, 0.2]]],  # a gap for the door
    "doors": [[[1.0, 0.2], [1.8, 0.2]]],
    "windows": [],
    "rooms": [{"polygon": [[0.2, 0.2], [3.0, 0.2], [3.0, 2.5], [0.2, 2.5]], "label": "living"}],
}


def _paths(obj, prefix=()):
    """Every path into a JSON object (to put a hostile value anywhere)."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


PLAN_PATHS = list(_paths(VALID_PLAN))[1:]


def _set(obj, path, value):
    for key in path[:-1]:
        obj = obj[key]
    obj[path[-1]] = value


def _parse_plan_text(text: str, where: str):
    with open(where, "w", encoding="utf-8") as f:
        f.write(text)
    try:
        fp = floorplan.Floorplan.from_json(where)
    except InputError as e:  # one line per problem (a checker may list several)
        assert all("\n" not in line and line.startswith(where) for line in e.lines())
        return None
    # A plan that was accepted is usable: finite, inside its raster, renders.
    assert all(np.all(np.isfinite(s)) for s in (fp.walls, fp.doors, fp.windows, *fp.rooms))
    assert 1 <= fp.width_px <= plan_geometry.MAX_RASTER_PX and 1 <= fp.height_px <= plan_geometry.MAX_RASTER_PX
    assert plan_geometry.render_gray(fp).shape == (fp.height_px, fp.width_px)
    return fp


@SETTINGS
@given(edits=st.lists(st.tuples(st.sampled_from(PLAN_PATHS), garbage), min_size=1, max_size=3))
def test_floorplan_json_with_hostile_values_anywhere(edits):
    plan = copy.deepcopy(VALID_PLAN)
    for path, value in edits:
        try:
            _set(plan, path, value)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit replaced the container
    with tempfile.TemporaryDirectory() as d:
        _parse_plan_text(json.dumps(plan), os.path.join(d, "plan.json"))  # json.dumps writes NaN/Infinity


@SETTINGS
@given(doc=garbage)
def test_floorplan_json_of_nested_garbage(doc):
    with tempfile.TemporaryDirectory() as d:
        assert _parse_plan_text(json.dumps(doc), os.path.join(d, "plan.json")) is None


@SETTINGS
@given(coord=st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e12]),
       where=st.sampled_from(["walls", "rooms", "doors"]), size=st.booleans())
def test_floorplan_non_finite_or_huge_coordinate_is_one_line(coord, where, size):
    plan = copy.deepcopy(VALID_PLAN)
    target = plan["rooms"][0]["polygon"] if where == "rooms" else plan[where][0]
    (target[0] if where == "rooms" else target[0])[0] = coord
    if size:
        plan.update(width_px=80, height_px=60)
    with tempfile.TemporaryDirectory() as d:
        assert _parse_plan_text(json.dumps(plan), os.path.join(d, "plan.json")) is None


def test_valid_plan_parses():
    with tempfile.TemporaryDirectory() as d:
        assert _parse_plan_text(json.dumps(VALID_PLAN), os.path.join(d, "plan.json")) is not None


# --------------------------------------------------------------------------- tables, scenes, splits

cells = st.one_of(numbers.map(repr), st.sampled_from(["nan", "inf", "-inf", "NaN", "1e999", "0x10", "", "x", "1,2",
                                                        "\x00", "é", "--1", "1e", "+", "١"]))
lines = st.lists(cells, max_size=7).map(" ".join)
table_texts = st.one_of(st.lists(lines, max_size=8).map("\n".join), st.binary(max_size=64).map(
    lambda b: b.decode("latin-1")))


@SETTINGS
@given(text=table_texts, min_cols=st.integers(1, 5))
def test_read_table_never_raises(text, min_cols):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "t.txt")
        with open(path, "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write(text)
        from pathlib import Path

        array, numbers_, problems = layouts.read_table(Path(path), "s", min_cols, "pose")
        assert array.ndim == 2 and len(array) == len(numbers_) and np.all(np.isfinite(array))
        assert array.shape[1] >= min_cols or len(array) == 0
        for p in problems:
            assert "\n" not in str(p.to_error())


def _scene_template(layout: str, root: str) -> None:
    spec = layouts.get_layout(layout)
    rng = np.random.default_rng(0)
    n, h, w = 3, 40, 50
    gray = np.full((h, w), 255, np.uint8)
    gray[0, :] = gray[-1, :] = gray[:, 0] = gray[:, -1] = 0
    semantic = np.repeat(gray[..., None], 3, axis=-1)
    poses = np.array([[10.5, 12.5, 0.3], [30.5, 20.5, 2.0], [25.5, 30.5, 5.0]])
    writer.write_scene(root, "scene_0", layout, [rng.integers(0, 255, (16, 24, 3), np.uint8) for _ in range(n)],
                       poses, rng.uniform(0.5, 3, (n, 40)), gray, semantic=semantic if spec.semantic_map_file else None,
                       semantic_rays=np.ones((n, 40), np.int64) if spec.semantic_rays_required else None)
    writer.write_split(root, {"train": ["scene_0"]})


@pytest.fixture(scope="module")
def scene_templates(tmp_path_factory):
    out = {}
    for layout in layouts.LAYOUTS:
        root = tmp_path_factory.mktemp(layout)
        _scene_template(layout, str(root))
        out[layout] = str(root)
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(layout=st.sampled_from(sorted(layouts.LAYOUTS)), which=st.sampled_from(["pose", "depth", "semantic"]),
       text=table_texts)
def test_pose_and_depth_files_of_every_layout(scene_templates, layout, which, text):
    spec = layouts.get_layout(layout)
    name = {"pose": spec.pose_file, "depth": spec.depth_file, "semantic": spec.semantic_ray_file}[which]
    if name is None:
        return
    with tempfile.TemporaryDirectory() as d:
        root = os.path.join(d, "data")
        shutil.copytree(scene_templates[layout], root)
        with open(os.path.join(root, "scene_0", name), "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write(text)
        try:
            ds = layouts.open_dataset(root, layout, "train")
        except InputError as e:
            assert "\n" not in str(e)
            return
        for i in range(len(ds)):  # an accepted dataset reads: finite poses inside the map, off the walls
            sample = ds[i]
            assert np.all(np.isfinite(sample.pose)) and 0 <= sample.pose[2] < 2 * math.pi
            assert 0 <= sample.pose[0] < sample.map_gray.shape[1] and 0 <= sample.pose[1] < sample.map_gray.shape[0]


split_docs = st.one_of(
    garbage,
    st.dictionaries(st.one_of(st.text(max_size=5), st.integers(), st.none()),
                    st.one_of(st.lists(st.one_of(st.text(max_size=6), st.integers(), st.floats(), st.none()),
                                       max_size=5), garbage), max_size=4),
)


@SETTINGS
@given(doc=split_docs, raw=st.one_of(st.none(), st.text(max_size=40)))
def test_split_files(doc, raw):
    import yaml

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "split.yaml")
        with open(path, "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write(raw if raw is not None else yaml.safe_dump(doc))
        try:
            splits = layouts.read_splits(path)
        except InputError as e:
            assert "\n" not in str(e)
            return
        assert all(isinstance(k, str) and all(isinstance(s, str) for s in v) for k, v in splits.items())
        seen = [s for v in splits.values() for s in v]
        assert len(seen) == len(set(seen))


# --------------------------------------------------------------------------- config overrides

BASE = configlib.apply_overrides(experiment.stage1_base(), [])
KEYS = sorted(configlib._leaf_keys(BASE))
values = st.one_of(st.sampled_from(["nan", ".nan", "inf", "-.inf", "1e999", "-1", "0", "[1, 2]", "[.nan, 3]", "{a: 1}",
                                    "true", "null", "", "'x'", "[", "1e-4", "3", "- x"]),
                   st.text(max_size=10), numbers.map(repr))


@SETTINGS
@given(items=st.lists(st.tuples(st.one_of(st.sampled_from(KEYS), st.text(max_size=12)), values), min_size=1,
                      max_size=3))
def test_config_overrides(items):
    overrides = [f"--config.{k}={v}" for k, v in items]
    try:
        config = configlib.apply_overrides(BASE, overrides)
    except InputError as e:
        assert "\n" not in str(e)
        return
    for key in KEYS:  # every accepted number is finite
        node = config
        for part in key.split("."):
            node = node[part]
        for v in (node if isinstance(node, (list, tuple)) else [node]):
            if isinstance(v, float):
                assert math.isfinite(v), (key, v)
