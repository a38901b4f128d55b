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
    # A door 0.3 m beside its wall is past every safe repair: listed, exit 2, nothing written,
    # and the repairs it would make are said as such.
    bad = tmp_path / "bad.json"
    plan(doors=[DOOR, [[4.81, 1.51], [4.81, 2.41]]], rooms=(A, B, [[1.0, 1.0], [1.5, 1.0], [1.5, 1.5]])).to_json(bad)
    before = bad.read_bytes()
    never = tmp_path / "never.json"
    r = _check(bad, "--fix", "--out", never)
    assert r.returncode == 2 and not never.exists()
    assert r.stderr.count("\n") == 1 and "[off-wall-line]" in r.stderr  # the label box is dropped, the door is not
    assert "would fix (not written): dropped room 2 from the rooms" in r.stdout
    assert "nothing written, the plan is unchanged" in r.stdout
    r = _check(bad, "--fix", "--keep-small-rooms", "--out", never)
    assert r.returncode == 2 and r.stderr.count("\n") == 2 and "[room-too-small]" in r.stderr
    assert _check(bad, "--fix", "--out", bad).returncode == 2 and bad.read_bytes() == before  # in place: untouched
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


# --------------------------------------------------------------------------- repairs of literal plans

# Each room's outline as walls (a literal conversion): the wall between A and B is drawn twice,
# and both copies run through the door.
OUTLINES = [[A[i], A[(i + 1) % 4]] for i in range(4)] + [[B[i], B[(i + 1) % 4]] for i in range(4)]


def _doorway_open(fp: F.Floorplan, door, margin: float = 0.1) -> bool:
    """Whether map.png is white along the middle of ``door``: its gap is cut in every wall there."""
    gray = plan_geometry.render_gray(fp)
    d = np.asarray(door, float)
    ts = np.linspace(margin, 1 - margin, 50)[:, None]
    px = np.floor((d[0] + ts * (d[1] - d[0])) / fp.resolution).astype(int)
    return bool((gray[px[:, 1], px[:, 0]] == 255).all())


def test_fix_drops_small_rooms_from_the_rooms_and_keeps_their_walls():
    box = [[1.0, 1.0], [1.5, 1.0], [1.5, 1.5], [1.0, 1.5]]  # a 0.25 m² label box drawn as a room
    walls = [TOP, RIGHT, BOTTOM, LEFT] + MID + [[box[i], box[(i + 1) % 4]] for i in range(4)]
    fp = plan(walls, rooms=(A, box, B), room_labels=("living", "label", "bed"))
    (f,) = errors_of(fp)
    assert f.kind == "room-too-small" and f.fix == "drops it from the rooms (its walls stay)"
    fixed, changes = C.repair(fp)
    assert len(changes) == 1 and changes[0].startswith("dropped room 1 (label) from the rooms: 0.25 m² of floor")
    assert errors_of(fixed) == [] and fixed.room_labels == ("living", "bed")
    np.testing.assert_array_equal(fixed.rooms[1], B)
    np.testing.assert_array_equal(fixed.walls, fp.walls)  # the box's walls stay obstacles
    keep = C.CheckConfig(keep_small_rooms=True)
    kept, changes = C.repair(fp, keep)
    assert changes == [] and len(kept.rooms) == 3
    assert [(f.kind, f.fix) for f in errors_of(kept, keep)] == [("room-too-small", None)]


def test_fix_cuts_every_wall_piece_under_a_door():
    # Both outlines, a third copy in two collinear pieces that meet inside the doorway, and a
    # fourth drawn 3 deg off the line (along the door within the checker's 5 deg).
    pieces = [[[4.51, 0.51], [4.51, 2.0]], [[4.51, 2.0], [4.51, 3.51]]]
    tilted = [[4.48, 1.3], [4.48 + 1.3 * np.tan(np.radians(3)), 2.6]]
    fp = plan(OUTLINES + pieces + [tilted])
    crossing = sorted(int(f.subject.split()[1]) for f in errors_of(fp))
    assert crossing == [1, 7, 8, 9, 10] and {f.kind for f in errors_of(fp)} == {"wall-crosses-door"}
    assert not _doorway_open(fp, DOOR)
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == [] and _doorway_open(fixed, DOOR)
    cut = sorted(int(c.rsplit(" ", 1)[1]) for c in changes if c.startswith("cut door 0's gap"))
    assert cut == crossing
    again, more = C.repair(fixed)  # nothing left to cut
    assert more == [] and len(again.walls) == len(fixed.walls)


def test_fix_moves_a_door_onto_its_wall_line_only_when_that_is_clear():
    fp = plan(OUTLINES, doors=[[[4.59, 1.51], [4.59, 2.41]]])  # 8 cm beside the (doubled) wall line
    (f,) = errors_of(fp)
    assert f.kind == "off-wall-line" and f.fix == "moves it 0.080 m onto the line"
    fixed, changes = C.repair(fp)
    assert changes[0] == "moved door 0 (4.590, 1.510)-(4.590, 2.410) 0.080 m across its line onto walls 1, 7"
    np.testing.assert_allclose(fixed.doors[0][:, 0], 4.51)
    assert errors_of(fixed) == [] and _doorway_open(fixed, DOOR)
    # 0.3 m beside its wall: past the 0.15 m snap, nothing moves.
    far = plan(OUTLINES, doors=[[[4.81, 1.51], [4.81, 2.41]]])
    assert [(f.kind, f.fix) for f in errors_of(far)] == [("off-wall-line", None)]
    assert not any(c.startswith("moved") for c in C.repair(far)[1])
    # Between two wall lines 16 cm apart: which one is meant is not clear, nothing moves.
    b2 = [[x + 0.16 if x == 4.51 else x, y] for x, y in B]
    two = plan([[A[i], A[(i + 1) % 4]] for i in range(4)] + [[b2[i], b2[(i + 1) % 4]] for i in range(4)],
               doors=[[[4.59, 1.51], [4.59, 2.41]]], rooms=(A, b2))
    assert [(f.kind, f.fix) for f in errors_of(two)] == [("off-wall-line", None)]


def test_a_wall_beside_the_door_line_is_found_and_the_door_centred():
    t = 0.12  # faces at 4.45 and 4.57, the door drawn 5 cm off the centre line, 0.11 m from one face
    a = [[0.51, 0.51], [4.45, 0.51], [4.45, 3.51], [0.51, 3.51]]
    b = [[4.57, 0.51], [7.51, 0.51], [7.51, 3.51], [4.57, 3.51]]
    walls = [[r[i], r[(i + 1) % 4]] for r in (a, b) for i in range(4)]
    fp = plan(walls, doors=[[[4.46, 1.51], [4.46, 2.41]]], rooms=(a, b), wall_thickness=t)
    found = {f.kind: f for f in errors_of(fp)}
    assert sorted(found) == ["wall-beside-door", "wall-crosses-door"]
    beside = found["wall-beside-door"]
    assert beside.subject == "wall 7" and beside.distance_m == pytest.approx(0.11)
    assert beside.fix == "moves the door 0.050 m onto the middle of its walls"
    fixed, changes = C.repair(fp)
    assert changes[0].startswith("moved door 0 (4.460, 1.510)-(4.460, 2.410) 0.050 m across its line onto walls 1, 7")
    np.testing.assert_allclose(fixed.doors[0][:, 0], 4.51)
    assert errors_of(fixed) == [] and _doorway_open(fixed, fixed.doors[0])
    assert sum(c.startswith("closed the 0.120 m wall body") for c in changes) == 2


def test_fix_trims_a_door_drawn_past_the_corner():
    # A on the left; C and D on the right, split at y = 2.01; the door from A to D starts 6 cm
    # up in C's side, across the wall between C and D.
    c = [[4.51, 0.51], [7.51, 0.51], [7.51, 2.01], [4.51, 2.01]]
    d = [[4.51, 2.01], [7.51, 2.01], [7.51, 3.51], [4.51, 3.51]]
    walls = [[r[i], r[(i + 1) % 4]] for r in (A, c, d) for i in range(4)]
    fp = plan(walls, doors=[[[4.51, 1.95], [4.51, 2.85]]], rooms=(A, c, d))
    across = [f for f in errors_of(fp) if "crosses door 0" in f.message]
    assert {f.subject for f in across} == {"wall 6", "wall 8"}  # C's bottom and D's top edge
    assert all(f.fix == "trims the door's end to it" and f.distance_m == pytest.approx(0.06) for f in across)
    fixed, changes = C.repair(fp)
    assert changes[0].startswith("trimmed door 0's end (4.510, 1.950) to (4.510, 2.010) (0.060 m, where wall")
    assert errors_of(fixed) == [] and not any("out of wall 7" in c for c in changes)  # C's side keeps its wall
    np.testing.assert_allclose(sorted(fixed.doors[0][:, 1]), [2.01, 2.85])


def test_fix_drops_a_door_that_spans_no_wall():
    passage = [[[4.51, 0.51], [4.51, 1.2]], [[4.51, 2.8], [4.51, 3.51]]]  # an open passage 1.6 m wide
    walls = [OUTLINES[i] for i in (0, 2, 3, 4, 5, 6)] + passage + passage
    fp = plan(walls, doors=[DOOR, [[4.51, 1.6], [4.51, 2.4]]][1:])
    (f,) = errors_of(fp)
    assert f.kind == "no-wall" and f.fix == "drops the door"
    fixed, changes = C.repair(fp)
    assert changes == ["dropped door 0 (4.510, 1.600)-(4.510, 2.400): no wall runs along it (its ends are 0.400 m "
                       "and 0.400 m from the nearest wall), so it is no gap in any wall"]
    assert len(fixed.doors) == 0 and errors_of(fixed) == []
    np.testing.assert_array_equal(fixed.walls, fp.walls)  # the raster stays as it was


# T-junctions in a doorway: a wall of room B that ends on the line of the 1.4 m door from A
# into B (4.51, 1.21-2.61), poking 1 mm through it, and how far it runs into B.
WIDE = [[4.51, 1.21], [4.51, 2.61]]


def _tee(y: float, length: float) -> list[list[float]]:
    return [[4.509, y], [4.51 + length, y]]


def _pieces_within(pieces: np.ndarray, door) -> list[tuple[float, float]]:
    """Each piece as its extent along ``door`` (metres from its first end), asserting that it
    lies on the door's line and within its span."""
    d = np.asarray(door, float)
    u = (d[1] - d[0]) / np.hypot(*(d[1] - d[0]))
    out = []
    for p in pieces:
        off = np.abs(plan_geometry._cross(u, p - d[0]))
        t = sorted(float((x - d[0]) @ u) for x in p)
        assert off.max() < 1e-6 and -1e-6 < t[0] < t[1] < np.hypot(*(d[1] - d[0])) + 1e-6, (p, door)
        out.append((t[0], t[1]))
    return sorted(out)


@pytest.mark.parametrize("length, thickness, stub", [
    (0.09, 0.0, True),  # a 9 cm artefact of the annotation's wall thickness
    (0.149, 0.0, True),  # just under stub_m
    (0.18, 0.0, False),  # longer than stub_m: a partition, the door is split at it
    (0.18, 0.2, True),  # shorter than the plan's 0.2 m walls
])
def test_fix_drops_a_stub_ending_in_a_doorway(length, thickness, stub):
    fp = plan(OUTLINES + [_tee(1.71, length)], doors=[WIDE], wall_thickness=thickness)
    (f,) = [f for f in errors_of(fp) if f.subject == "wall 8"]
    assert f.kind == "wall-crosses-door" and f.distance_m == pytest.approx(0.5)
    assert f.fix == ("drops the stub" if stub else "splits the door at it") and "ending on its line" in f.message
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == []
    if stub:
        head = f"dropped wall 8 (4.509, 1.710)-({4.51 + length:.3f}, 1.710) ({length + 0.001:.3f} m): "
        assert changes[0].startswith(head + "a stub ending on door 0's line inside its opening")
        bare, _ = C.repair(plan(OUTLINES, doors=[WIDE], wall_thickness=thickness))
        np.testing.assert_array_equal(fixed.walls, bare.walls)  # nothing else changed
        np.testing.assert_array_equal(fixed.doors, [WIDE])
    else:
        assert not any(c.startswith("dropped wall") for c in changes) and len(fixed.doors) == 2
    assert C.repair(fixed)[1] == []


def test_a_short_wall_joined_to_another_is_no_stub():
    # The last 9 cm of a partition drawn in two pieces: dropping it would open the partition's end.
    fp = plan(OUTLINES + [_tee(1.81, 0.09), [[4.6, 1.81], [5.8, 1.81]]], doors=[WIDE])
    (f,) = [f for f in errors_of(fp) if f.subject == "wall 8"]
    assert f.fix == "splits the door at it"
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == [] and len(fixed.walls) >= len(fp.walls) and not any("stub" in c for c in changes)


@pytest.mark.parametrize("y, kept", [
    (1.91, [(0.0, 0.7), (0.7, 1.4)]),  # in the middle: two doors, one into each side of the partition
    (1.51, [(0.3, 1.4)]),  # 0.3 m from the end: that side is no door, the rest is
])
def test_fix_splits_a_door_at_a_partition_ending_in_its_opening(y, kept):
    part = _tee(y, 1.2)
    fp = plan(OUTLINES + [part], doors=[WIDE])
    (f,) = [f for f in errors_of(fp) if f.subject == "wall 8"]
    assert f.fix == "splits the door at it" and "a 1.201 m partition ending on its line" in f.message
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == []
    (line,) = [c for c in changes if c.startswith("split")]
    assert line.startswith("split door 0 (4.510, 1.210)-(4.510, 2.610) at wall 8 (a partition ending on its line "
                           f"inside the opening) into {len(kept)} piece")
    assert ("narrower than the 0.5 m minimum door" in line) == (len(kept) == 1)
    np.testing.assert_allclose(_pieces_within(fixed.doors, WIDE), kept, atol=1e-6)
    assert all(_doorway_open(fixed, d) for d in fixed.doors)
    assert any(np.array_equal(w, part) for w in fixed.walls)  # the partition stays, ...
    bare, _ = C.repair(plan(OUTLINES, doors=[WIDE]))
    untouched = [w for w in bare.walls if not np.allclose(w[:, 0], 4.51)]  # ... and every wall off the door's line
    assert all(any(np.array_equal(w, v) for v in fixed.walls) for w in untouched)
    if len(kept) == 1:  # the dropped side keeps its walls: closed
        assert not _doorway_open(fixed, [[4.51, 1.21], [4.51, 1.51]])
    again, more = C.repair(fixed)  # the pieces are two doors, not one split door
    assert more == [] and len(again.doors) == len(kept)


def test_fix_splits_a_long_door_across_two_partitions():
    # A 3 m opening in the right wall of B, at two junctions; the middle piece is 0.3 m.
    door = [[7.51, 0.6], [7.51, 3.4]]
    parts = [[[7.511, 2.0], [6.4, 2.0]], [[7.511, 2.3], [6.4, 2.3]]]
    fp = plan(OUTLINES + parts, doors=[DOOR, door])
    found = [f for f in errors_of(fp) if "crosses door 1" in f.message]
    assert [f.fix for f in found] == ["splits the door at it"] * 2
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == []
    (line,) = [c for c in changes if c.startswith("split")]
    assert "at walls 8, 9 (partitions ending on its line inside the opening) into 2 pieces" in line
    assert "dropped (7.510, 2.000)-(7.510, 2.300) (0.300 m): narrower than the 0.5 m minimum door" in line
    np.testing.assert_array_equal(fixed.doors[0], DOOR)
    np.testing.assert_allclose(_pieces_within(fixed.doors[1:], door), [(0.0, 1.4), (1.7, 2.8)], atol=1e-6)


def test_fix_keeps_the_side_where_the_door_is_when_the_other_is_a_plain_wall():
    # Gap style: B's left wall has its gap at 1.51-2.41; the door is drawn on over the wall to
    # 3.0, past a partition at 2.41. The piece over the wall is no door.
    part = [[4.509, 2.41], [5.8, 2.41]]
    fp = plan(walls=[TOP, RIGHT, BOTTOM, LEFT] + MID + [part], doors=[[[4.51, 1.51], [4.51, 3.0]]])
    found = {f.subject: f for f in errors_of(fp)}
    assert found["wall 5"].fix == "drops the door's piece over it (a plain wall)"
    assert found["wall 6"].fix == "splits the door at it"
    fixed, changes = C.repair(fp)
    assert errors_of(fixed) == [] and not any(c.startswith("cut") for c in changes)
    assert changes[0].endswith("dropped (4.510, 2.410)-(4.510, 3.000) (0.590 m): over a plain wall, where the rest of "
                               "the door is a gap")
    np.testing.assert_allclose(fixed.doors, [DOOR])
    np.testing.assert_array_equal(fixed.walls, fp.walls)


@pytest.mark.parametrize("walls, message", [
    # A wall straight through the doorway, 0.4 m on both sides: not a junction.
    ([[[4.11, 1.91], [4.91, 1.91]]], "running through the doorway"),
    # A partition in the middle of a 0.9 m door: no piece beside it is a door.
    ([_tee(1.96, 1.2)], "with no piece at least 0.5 m wide beside it"),
])
def test_a_junction_no_repair_can_make_safe_stays_an_error(tmp_path, walls, message):
    fp = plan(OUTLINES + walls, doors=[DOOR])
    (f,) = [f for f in errors_of(fp) if f.subject == "wall 8"]
    assert f.fix is None and message in f.message
    fixed, changes = C.repair(fp)
    (left,) = errors_of(fixed)  # the same wall (numbered in the repaired plan) still crosses the door
    assert left.kind == "wall-crosses-door" and message in left.message and left.at == pytest.approx(f.at)
    assert not any(c.startswith(("split", "dropped")) for c in changes)
    path, out = tmp_path / "plan.json", tmp_path / "fixed.json"
    fp.to_json(path)
    r = _check(path, "--fix", "--out", out)
    assert r.returncode == 2 and not out.exists() and "[wall-crosses-door]" in r.stderr


# The change lines that carry out a finding's fix (any one of them), by kind; {k} the door,
# {j} the wall or room, {k2} the second door of a split door.
REPAIR_LINES = {
    "zero-length": [r"dropped zero-length {what} {j} "],
    "split-door": [r"merged door pieces: door {k} .* and door {k2} "],
    "off-wall-line": [r"moved door {k} "],
    "no-wall": [r"dropped door {k} "],
    "end-overhang": [r"(snapped|moved|trimmed) door {k}\b"],
    "end-short": [r"(snapped|moved|trimmed) door {k}\b"],
    "covers-wall": [r"removed wall {j} "],
    "wall-crosses-door": [r"cut door {k}'s gap \(.*\) out of wall {j}$", r"(trimmed|moved) door {k}\b",
                          r"^dropped wall {j} .* a stub ending on door {k}'s line",
                          r"^split door {k} .* at walls? (\d+, )*{j}\b"],
    "wall-beside-door": [r"moved door {k} "],
    "room-too-small": [r"dropped room {j} "],
    "room-zero-area": [r"dropped room {j} "],
}


def _carried_out(f: C.Finding, changes: list[str], merged_into: dict[int, int]) -> bool:
    import re

    words = f.subject.split()
    doors = [int(m) for m in re.findall(r"\bdoors? (\d+)", f.subject + " " + f.message)]
    doors += [int(m) for m in re.findall(r"\bdoors \d+ and (\d+)", f.subject)]
    k = merged_into.get(doors[0], doors[0]) if doors else None
    fill = dict(what=words[0], j=words[1] if len(words) > 1 else "", k=k, k2=doors[-1] if doors else None)
    return any(re.search(p.format(**fill), c) for p in REPAIR_LINES[f.kind] for c in changes)


def test_fix_makes_literal_real_plans_valid_and_reports_every_repair(tmp_path, capsys):
    """60 plans as annotation sets convert literally (cf2loc_jax/synthetic/literal.py): --fix makes every one
    valid that has no defect past the safe repairs (at least 54), with a line for each fix the
    checker announced, nothing changed that no line names, and every doorway open in map.png;
    the others are refused and left as they were. The T-junctions injected (stubs, partitions,
    long doors across them) are each repaired: the stub dropped, the door split at the partition
    into pieces within its span."""
    import re

    from cf2loc_jax.floorplan import cli
    from cf2loc_jax.synthetic import literal as realplans

    valid_before = valid_after = refused = 0
    used = set()
    junctions = {"stubs": 0, "partitions": 0, "long_doors": 0}
    for seed, lit in enumerate(realplans.corpus()):
        path, out = tmp_path / f"plan_{seed:02d}.json", tmp_path / f"fixed_{seed:02d}.json"
        path.write_text(json.dumps(lit.plan))
        before = path.read_bytes()
        fp = F.Floorplan.from_json(path, validate=False)
        found = C.find_problems(fp)
        valid_before += not any(f.severity == C.ERROR for f in found)
        code = cli.main(["check", str(path), "--fix", "--out", str(out)])
        stdout = capsys.readouterr().out
        assert path.read_bytes() == before
        if lit.unfixable:
            assert code == 2 and not out.exists() and "nothing written, the plan is unchanged" in stdout, seed
            refused += 1
            continue
        assert code == 0, (seed, stdout)
        valid_after += 1
        changes = [line.split(": fixed: ", 1)[1] for line in stdout.splitlines() if ": fixed: " in line]
        used |= {c.split()[0] + (" " + c.split()[1] if c.startswith("dropped") else "") for c in changes}
        fixed = F.Floorplan.from_json(out)  # valid
        merges = [re.match(r"merged door pieces: door (\d+) .* and door (\d+) ", c) for c in changes]
        merged_into = {int(m[2]): int(m[1]) for m in merges if m}
        for f in found:
            if f.fix:
                assert _carried_out(f, changes, merged_into), (seed, f.line())
        # What no line names is as it was: rooms, walls, doors.
        named = lambda what, i: any(re.search(rf"\b{what} {i}\b", c) for c in changes)  # noqa: E731
        assert [i for i in range(len(fp.rooms)) if named("room", i)] == list(lit.small_rooms)
        kept_rooms = [r for i, r in enumerate(fp.rooms) if i not in lit.small_rooms]
        assert all(np.allclose(a, b) for a, b in zip(fixed.rooms, kept_rooms, strict=True))
        walls_now = {tuple(np.round(w, 6).ravel()) for w in fixed.walls}
        assert all(tuple(np.round(w, 6).ravel()) in walls_now for j, w in enumerate(fp.walls) if not named("wall", j))
        gone = {k for c in changes for k in map(int, re.findall(r"^dropped door (\d+) ", c))} | set(merged_into)
        assert gone >= set(lit.stray_doors)
        splits = {int(m[1]): int(m[2]) for c in changes if (m := re.match(r"split door (\d+) .* into (\d+) piece", c))}
        ids = [k for k in range(len(fp.doors)) if k not in gone for _ in range(splits.get(k, 1))]
        assert len(ids) == len(fixed.doors)
        for k, door in zip(ids, fixed.doors):
            reshaped = any(re.match(rf"(moved|trimmed|snapped) door {k}\b|merged door pieces: door {k} ", c)
                           for c in changes)
            if k in splits:  # a piece of the door, on its line and within its span, at least 0.5 m wide
                (lo, hi), = _pieces_within(door[None], fp.doors[k])
                assert hi - lo >= C.CheckConfig().min_door_m - 1e-6, (seed, k)
            else:
                assert reshaped or np.allclose(door, fp.doors[k]), (seed, k)
            assert _doorway_open(fixed, door), (seed, k)
        # The T-junctions: each stub dropped, each door across a partition split at it.
        for j, k in lit.stubs:
            assert any(re.match(rf"dropped wall {j} .* a stub ending on door {k}'s line", c) for c in changes), seed
        for j, k in lit.partitions:
            assert any(re.match(rf"split door {k} .* at walls? (\d+, )*{j}\b", c) for c in changes), (seed, j, k)
        assert set(lit.long_doors) <= {k for _, k in lit.partitions}
        for name in junctions:
            junctions[name] += len(getattr(lit, name))
        # Doors drawn off their line or past a corner are repaired, unless they stayed within the tolerance.
        for doors, flags, verbs in ((lit.off_line_doors, r"\[(off-wall-line|wall-beside-door)\b", "moved"),
                                    (lit.overshooting_doors, r"crosses door {k} |\[end-overhang\b", "trimmed|snapped")):
            for k in doors:
                flagged = any(re.search(flags.format(k=k), f.text()) and re.search(rf"\bdoor {k} ", f.text())
                              for f in found)
                repaired = any(re.match(rf"({verbs}) door {k}\b", c) for c in changes)
                assert repaired or not flagged, (seed, k)
        pairs = list(zip(lit.leaves[::2], lit.leaves[1::2]))
        assert all(merged_into.get(b) == a for a, b in pairs), seed
    assert valid_before == 0 and valid_after >= 54 and valid_after + refused == realplans.CORPUS_SIZE
    assert used >= {"cut", "closed", "moved", "trimmed", "snapped", "merged", "dropped door", "dropped room",
                    "dropped wall", "split"}
    assert junctions["stubs"] >= 15 and junctions["partitions"] >= 20 and junctions["long_doors"] >= 10, junctions


@pytest.mark.parametrize("target", ["FOLDER", "/proc/fixed.json", "UNDER_FILE"])
def test_cli_fix_out_that_cannot_be_written_is_one_line(tmp_path, capsys, target):
    """--out a folder, under /proc or under a file: one line naming --out, exit 2, the plan untouched."""
    from cf2loc_jax.floorplan import cli

    if target == "/proc/fixed.json" and not os.path.isdir("/proc"):
        pytest.skip("no /proc")
    path = tmp_path / "p.json"
    plan().to_json(path)
    before = path.read_bytes()
    (tmp_path / "folder").mkdir()
    (tmp_path / "a_file").write_text("x")
    out = {"FOLDER": str(tmp_path / "folder"), "UNDER_FILE": str(tmp_path / "a_file" / "f.json")}.get(target, target)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(["check", str(path), "--fix", "--out", out])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--out" in err[0] and "Traceback" not in err[0], err
    assert path.read_bytes() == before and os.path.isdir(tmp_path / "folder")


def test_literal_plans_command_writes_repaired_plans(tmp_path):
    """``python -m cf2loc_jax.synthetic.literal --fix``: every written plan valid, the unfixable
    ones left out and counted; without --fix the literal plans as drawn; a used folder refused."""
    from cf2loc_jax.synthetic import literal

    out = tmp_path / "plans"
    r = subprocess.run([sys.executable, "-m", "cf2loc_jax.synthetic.literal", "--out", str(out), "--plans", "24",
                        "--fix"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    names = sorted(os.listdir(out))
    unfixable = [s for s in range(24) if literal.literal_plan(s).unfixable]
    assert unfixable and len(names) == 24 - len(unfixable) and f"{len(unfixable)} left out" in r.stdout
    for name in names:
        fp = F.Floorplan.from_json(str(out / name), validate=False)
        assert not [f for f in C.find_problems(fp) if f.severity == C.ERROR], name
    raw, _ = literal.write_plans(str(tmp_path / "raw"), 3, seed=0)
    assert raw == 3 and json.loads((tmp_path / "raw" / "plan_0000.json").read_text()) == literal.literal_plan(0).plan
    r = subprocess.run([sys.executable, "-m", "cf2loc_jax.synthetic.literal", "--out", str(out), "--plans", "2"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "holds files" in r.stderr
