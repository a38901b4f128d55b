"""The floorplan checker: every problem at once, told apart, with distances; the safe repairs;
the loader's new rules; ``python -m cf2loc_jax.floorplan check``."""

import json
import logging
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from cf2loc_jax.floorplan import plan as F

from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.floorplan import check as C
from cf2loc_jax.core.errors import InputError, InputErrors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RES = 0.02
TOL = 0.04  # thin walls at 0.02 m/px: max(2 px, 2 cm)
A = [[0.51, 0.51], [4.51, 0.51], [4.51, 3.51], [0.51, 3.51]]
B = [[4.51, 0.51], [7.51, 0.51], [7.51, 3.51], [4.51, 3.51]]
TOP, RIGHT, BOTTOM, LEFT = ([[0.51, 0.51], [7.51, 0.51]], [[7.51, 0.51], [7.51, 3.51]],
                            [[7.51, 3.51], [0.51, 3.51]], [[0.51, 3.51], [0.51, 0.51]])
MID = [[[4.51, 0.51], [4.51, 1.51]], [[4.51, 2.41], [4.51, 3.51]]]  # with a gap for DOOR
DOOR = [[4.51, 1.51], [4.51, 2.41]]


def plan(walls=None, doors=(DOOR,), rooms=(A, B), **kw) -> F.Floorplan:
    """Two thin-walled rooms side by side with a door between them (gap style by default)."""
    walls = [TOP, RIGHT, BOTTOM, LEFT] + MID if walls is None else walls
    return F.Floorplan.fit(walls, [np.asarray(r) for r in rooms], RES, doors=np.asarray(doors).reshape(-1, 2, 2), **kw)


def errors_of(fp, cfg=C.CheckConfig()):
    return [f for f in C.find_problems(fp, cfg) if f.severity == C.ERROR]


def test_a_valid_plan_has_no_findings():
    assert C.find_problems(plan()) == []
    assert plan().validate() is not None


@pytest.mark.parametrize("walls, door, kind, distance", [
    # The door runs past the corner, 6 cm beyond the right wall.
    ([[[0.51, 0.51], [6.8, 0.51]], RIGHT, BOTTOM, LEFT] + MID, [[6.8, 0.51], [7.57, 0.51]], "end-overhang", 0.06),
    # An opening 1.6 m wide with a 0.8 m door in its middle: no wall under or beside it.
    ([TOP, RIGHT, BOTTOM, LEFT, [[4.51, 0.51], [4.51, 1.2]], [[4.51, 2.8], [4.51, 3.51]]],
     [[4.51, 1.6], [4.51, 2.4]], "no-wall", 0.4),
    # The door's only wall is a stub it covers whole: cutting the gap leaves nothing to hold it.
    ([TOP, RIGHT, BOTTOM, LEFT, [[4.51, 1.6], [4.51, 2.3]]], [[4.51, 1.5], [4.51, 2.4]], "covers-wall", 1.11),
    # 10 cm beside the wall line.
    (None, [[4.61, 1.51], [4.61, 2.41]], "off-wall-line", 0.10),
    # Stops 10 cm before the wall piece it should reach.
    (None, [[4.51, 1.51], [4.51, 2.31]], "end-short", 0.10),
])
def test_the_ways_a_door_is_not_on_a_wall_are_told_apart(walls, door, kind, distance):
    found = [f for f in errors_of(plan(walls, doors=[door]))]
    assert [f.kind for f in found] == [kind], [f.line() for f in found]
    assert found[0].distance_m == pytest.approx(distance, abs=1e-6)
    assert found[0].at is not None and f"{distance:.3f} m" in found[0].message
    assert "not on a wall" in found[0].message or kind == "covers-wall"


def test_end_exactly_at_the_tolerance_passes_in_memory_and_after_json(tmp_path):
    cfg = C.CheckConfig(end_tol_m=0.0412345678)  # a tolerance the JSON's 6 decimals cannot hold
    tol = C.touch_tol(plan(), cfg)
    y_wall = 1.5100004  # rounds down ...
    y_door = y_wall + tol  # ... while this rounds up: the rounded gap exceeds the tolerance
    walls = [TOP, RIGHT, BOTTOM, LEFT, [[4.51, 0.51], [4.51, y_wall]], MID[1]]
    fp = plan(walls, doors=[[[4.51, y_door], [4.51, 2.41]]])
    back = F.Floorplan.from_dict(fp.to_dict(), validate=False)
    assert back.doors[0, 0, 1] - back.walls[4, 1, 1] > tol  # the precondition that makes this test bite
    assert errors_of(fp, cfg) == [] and errors_of(back, cfg) == []
    path = tmp_path / "plan.json"
    fp.to_json(path)
    F.Floorplan.from_json(path, validate=False).validate(path, cfg)
    # One millimetre more is a problem, with its distance.
    worse = plan(walls, doors=[[[4.51, y_door + 0.001], [4.51, 2.41]]])
    (f,) = errors_of(worse, cfg)
    assert f.kind == "end-short" and f.distance_m == pytest.approx(tol + 0.001, abs=1e-9)


def test_walls_through_doors_are_rejected_and_fix_cuts_the_gaps(tmp_path):
    fp = plan([TOP, RIGHT, BOTTOM, LEFT, [[4.51, 0.51], [4.51, 3.51]]])  # drawn through the doorway
    (f,) = errors_of(fp)
    assert f.kind == "wall-crosses-door" and f.subject == "wall 4" and f.distance_m == pytest.approx(0.9)
    path = tmp_path / "plan.json"
    fp.to_json(path)
    with pytest.raises(InputError, match="wall-crosses-door"):
        F.Floorplan.from_json(path)
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == [] and any("cut door 0's gap (0.900 m) out of wall 4" in c for c in changes)
    assert fp.with_door_gaps().validate()  # with_door_gaps' output validates
    gray = plan_geometry.render_gray(fixed)
    row, col = int(1.96 / RES), int(4.51 / RES)
    assert gray[row, col] == 255 and plan_geometry.render_gray(fp)[row, col] == 0  # the doorway is open now
    # A wall crossing the doorway at right angles is caught too.
    across = plan([TOP, RIGHT, BOTTOM, LEFT] + MID + [[[4.3, 1.9], [4.8, 1.9]]])
    assert [(f.kind, f.subject) for f in errors_of(across)] == [("wall-crosses-door", "wall 6")]


def test_with_door_gaps_never_deletes_silently_nor_warns_on_zero_length():
    stub = [[4.51, 1.51], [4.51, 2.41]]  # the wall piece under the door, drawn as its own segment
    fp = plan([TOP, RIGHT, BOTTOM, LEFT] + MID + [stub, [[2.0, 2.0], [2.0, 2.0]]],
              doors=[DOOR, [[3.0, 0.51], [3.0, 0.51]]])
    with pytest.raises(InputError, match="wall 6 .* lies entirely under door 0"):
        fp.with_door_gaps()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy divide warnings on the zero-length door
        cut, changes = plan_geometry.cut_door_gaps(fp, on_covered="remove")
    assert changes == ["removed wall 6 (0.900 m): it lies entirely under door 0"]
    assert len(cut.walls) == len(fp.walls) - 1  # the zero-length wall is kept for the checker to report
    assert any(np.array_equal(w, [[2.0, 2.0], [2.0, 2.0]]) for w in cut.walls)
    kinds = sorted(f.kind for f in errors_of(cut))
    assert kinds == ["zero-length", "zero-length"]
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == [] and len(fixed.doors) == 1
    assert sum("dropped zero-length" in c for c in changes) == 2 and any("removed wall 6" in c for c in changes)


def test_door_gaps_in_thick_walls_close_the_body_even_at_a_wall_end():
    # A 0.12 m wall whose faces end where the door ends: each face is cut into one piece only.
    t = 0.12
    faces = [[[4.45, 0.51], [4.45, 2.41]], [[4.57, 0.51], [4.57, 2.41]]]
    fp = F.Floorplan.fit(faces + [TOP], [np.asarray(A)], RES, wall_thickness=t, doors=[[[4.51, 1.51], [4.51, 2.41]]])
    cut, changes = plan_geometry.cut_door_gaps(fp)
    jambs = [w for w in cut.walls if abs(w[0, 1] - w[1, 1]) < 1e-9 and abs(w[0, 0] - w[1, 0]) == pytest.approx(t)]
    assert len(jambs) == 2 and sum("closed" in c for c in changes) == 2
    again, more = plan_geometry.cut_door_gaps(cut)  # idempotent: nothing left to cut, no duplicate jambs
    assert more == [] and len(again.walls) == len(cut.walls)


def test_split_doors_are_one_finding_and_fix_merges_them():
    fp = plan(doors=[[[4.51, 1.51], [4.51, 1.96]], [[4.51, 1.96], [4.51, 2.41]]])
    found = errors_of(fp)
    assert [f.kind for f in found] == ["split-door"]  # the inner ends are not reported again
    fixed, changes = C.repair(fp)
    assert len(fixed.doors) == 1 and errors_of(fixed) == [] and "one 0.900 m door" in changes[0]
    np.testing.assert_allclose(sorted(fixed.doors[0][:, 1]), [1.51, 2.41])


def test_fix_snaps_small_overhangs_only():
    walls = [[[0.51, 0.51], [6.8, 0.51]], RIGHT, BOTTOM, LEFT] + MID
    fixed, changes = C.repair(plan(walls, doors=[DOOR, [[6.8, 0.51], [7.57, 0.51]]]))
    assert errors_of(fixed) == [] and any("snapped door 1's end (7.570, 0.510) to (7.510, 0.510)" in c for c in changes)
    far, changes = C.repair(plan(walls, doors=[DOOR, [[6.8, 0.51], [7.8, 0.51]]]))  # 0.29 m: not a snap
    assert [f.kind for f in errors_of(far)] == ["end-overhang"] and not any("snapped" in c for c in changes)


def test_rooms_below_the_minimum_area_are_rejected():
    box = [[1.0, 1.0], [1.5, 1.0], [1.5, 1.5], [1.0, 1.5]]  # a 0.25 m² label box
    fp = plan(rooms=(A, B, box))
    (f,) = errors_of(fp)
    assert f.kind == "room-too-small" and "0.25 m²" in f.message and f.subject == "room 2"
    assert errors_of(fp, C.CheckConfig(min_room_area_m2=0.2)) == []
    with pytest.raises(InputError, match="room-too-small"):
        fp.validate()


def test_openings_to_the_outside_are_warnings(caplog):
    walls = [TOP, RIGHT, BOTTOM, [[0.51, 3.51], [0.51, 2.41]], [[0.51, 1.51], [0.51, 0.51]]] + MID
    fp = plan(walls)
    (f,) = C.find_problems(fp)
    assert f.kind == "open-to-outside" and f.severity == C.WARNING and "room 0" in f.subject
    assert f.at[1] == pytest.approx(1.96, abs=0.05) and abs(f.at[0] - 0.51) < 0.05
    assert float(f.message.split(" m opening")[0].split()[-1]) == pytest.approx(0.9, abs=0.05)
    with caplog.at_level(logging.WARNING, logger="cf2loc_jax.floorplan"):
        assert fp.validate("plan.json") is fp  # valid: a warning, not an error
    assert any("plan.json" in r.getMessage() and "open-to-outside" in r.getMessage() for r in caplog.records)
    caplog.clear()
    fp.validate(warn=False)
    assert not caplog.records


def test_every_problem_at_once():
    walls = [[[0.51, 0.51], [6.8, 0.51]], RIGHT, BOTTOM, LEFT] + MID + [[[2.0, 2.0], [2.0, 2.0]]]
    doors = [[[4.61, 1.51], [4.61, 2.41]], [[6.8, 0.51], [7.57, 0.51]], [[2.0, 1.0], [2.0, 1.8]]]
    fp = plan(walls, doors=doors, rooms=(A, B, [[1.0, 1.0], [1.5, 1.0], [1.5, 1.5]]))
    kinds = sorted(f.kind for f in errors_of(fp))
    assert kinds == ["end-overhang", "no-wall", "off-wall-line", "room-too-small", "zero-length"]
    with pytest.raises(InputErrors) as e:
        fp.validate("p.json")
    assert len(e.value.lines()) == 5 and all(line.startswith("p.json: ") for line in e.value.lines())


# --------------------------------------------------------------------------- CLI


def _check(*args):
    return subprocess.run([sys.executable, "-m", "cf2loc_jax.floorplan", "check", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_cli_lists_every_problem_and_fix_writes_only_a_valid_plan(tmp_path):
    walls = [[[0.51, 0.51], [6.8, 0.51]], RIGHT, BOTTOM, LEFT, [[4.51, 0.51], [4.51, 3.51]],
             [[2.0, 2.0], [2.0, 2.0]]]
    doors = [[[4.51, 1.51], [4.51, 1.96]], [[4.51, 1.96], [4.51, 2.41]], [[6.8, 0.51], [7.57, 0.51]]]
    raw = tmp_path / "traced.json"
    plan(walls, doors=doors).to_json(raw)
    r = _check(raw)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert all(line.startswith(f"{raw}: ") for line in lines)
    kinds = sorted(line.rsplit("[", 1)[1].split(";")[0].rstrip("]") for line in lines)
    assert kinds == ["end-overhang", "open-to-outside", "split-door", "wall-crosses-door", "wall-crosses-door",
                     "zero-length"]
    out = tmp_path / "fixed.json"
    r = _check(raw, "--fix", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "snapped door" in r.stdout and "merged door pieces" in r.stdout and "dropped zero-length wall 5" in r.stdout
    assert "cut door" in r.stdout and f"wrote {out}" in r.stdout
    assert r.stderr.count("\n") == 1 and "open-to-outside" in r.stderr  # the entrance stays a warning
    F.Floorplan.from_json(out)  # the written plan loads
    assert _check(out).returncode == 0
    # Problems --fix cannot repair: listed, exit 2, nothing written.
    bad = tmp_path / "bad.json"
    plan(doors=[DOOR, [[2.0, 1.0], [2.0, 1.8]]], rooms=(A, B, [[1.0, 1.0], [1.5, 1.0], [1.5, 1.5]])).to_json(bad)
    r = _check(bad, "--fix", "--out", tmp_path / "never.json")
    assert r.returncode == 2 and not (tmp_path / "never.json").exists()
    assert r.stderr.count("\n") == 2 and "[no-wall]" in r.stderr and "[room-too-small]" in r.stderr
    assert "nothing written" in r.stdout
    assert _check(bad, "--min-room-area", "0.1").stderr.count("\n") == 1


@pytest.mark.parametrize("args, message", [
    (["--fix"], "--fix needs --out"),
    (["--out", "x.json"], "only written with --fix"),
    (["--min-room-area", "-1"], "min_room_area_m2"),
])
def test_cli_bad_usage_is_one_line(tmp_path, args, message):
    path = tmp_path / "p.json"
    plan().to_json(path)
    r = _check(path, *args)
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1


def test_cli_unreadable_plan_is_one_line(tmp_path):
    path = tmp_path / "p.json"
    path.write_text("{nope")
    r = _check(path)
    assert r.returncode == 2 and "not valid JSON" in r.stderr and str(path) in r.stderr
    assert r.stderr.count("\n") == 1
    path.write_text(json.dumps({"resolution": 0.02, "rooms": []}))
    r = _check(path)
    assert r.returncode == 2 and "missing required key 'walls'" in r.stderr and r.stderr.count("\n") == 1
