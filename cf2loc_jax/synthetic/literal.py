"""Literal real apartment plans: a seeded generator of floorplan JSON as annotation sets convert
to our schema when taken literally (walls and doors exactly as annotated).

``literal_plan(seed)`` draws one apartment: a rectangular footprint cut into rooms, some with a
closet or a shaft in a corner (the room an L around it), label boxes drawn as rooms, doors
between neighbouring rooms and one entrance. It is then written the way a literal conversion
writes it, with what real annotations are full of:

* every room polygon's edges become walls, so a wall between two rooms is drawn twice (once
  per room, with different extents where the rooms differ) and walls run through every door;
  outlines traced with extra clicks split an edge into collinear pieces, sometimes inside a
  doorway; each room is registered a centimetre or two off its neighbours;
* closets, shafts and label boxes are rooms below 1 m²;
* doors a few centimetres beside their wall line, or 5-12 cm off it; doors drawn past the
  corner into the side wall; double doors drawn as their two leaves; doors annotated in an
  open passage (no wall there);
* thin-walled plans (rooms share the wall line) and thick-walled ones (rooms are the faces,
  the door on the wall's centre line, the outside face of the exterior walls not drawn);
* T-junctions in doorways, drawn from a stream of their own (the rest of each plan is as without
  them): a stub of 3-13 cm ending on a door's line inside its opening (``Literal.stubs``), a
  partition of 0.5-1.7 m ending there (``Literal.partitions``), and long doors of 1.5-5.6 m drawn
  across one or two such partitions (``Literal.long_doors``);
* now and then a defect no safe repair can fix (``Literal.unfixable``): a door 0.25-0.4 m
  beside any wall, or a wall drawn straight through a doorway.

``Literal`` keeps what was injected, so a test can demand that ``--fix`` reports each repair.

``python -m cf2loc_jax.synthetic.literal --out DIR --plans N [--fix]`` writes such plans (with
``--fix`` repaired by ``floorplan check --fix``'s rules, the unfixable ones left out): a test
world of real-looking apartment layouts to render with ``synthetic --floorplan DIR``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cf2loc_jax.core import errors, validate
from cf2loc_jax.floorplan import check as floorplan_check
from cf2loc_jax.floorplan.plan import Floorplan

CORPUS_SIZE = 60
MIN_ROOM_AREA_M2 = 1.0  # the checker's default minimum
MARGIN_M = 0.6  # the footprint's distance from the raster origin
FOOTPRINT_M = ((7.0, 13.0), (5.5, 10.0))  # width and height ranges of the apartment
ROOMS = (4, 8)  # rooms per apartment, from .. below
CUT_AT = (0.35, 0.65)  # where along its long side a room is cut in two
MIN_SIDE_M = 2.2  # rooms are not cut below this side
GRID_M = 0.05  # room corners lie on this grid before the annotation noise
MIN_SHARED_M = 1.2  # two rooms share a wall line at least this long to be neighbours
DOOR_WIDTH_M = (0.7, 0.95)
ENTRANCE_WIDTH_M = (0.85, 1.0)
EXTRA_DOOR_P = 0.2  # a door between rooms already connected
PASSAGE_P = 0.35  # such a connection is an open passage (thin walls): no wall, a door annotated in it
CLOSETS = (0, 3)  # closets or shafts per apartment, from .. below
CLOSET_M = ((0.55, 0.85), (0.7, 1.1))  # their width and depth ranges ...
CLOSET_MAX_M2 = 0.95  # ... below this area
CLOSET_DOOR_CLEAR_M = 1.3  # a closet keeps this far (per axis) from the doors placed before it
CLOSET_P = 0.7  # a corner box is a closet with a door (else a shaft)
LABEL_P = 0.3  # a room holds a label box drawn as a room ...
LABEL_M = ((0.6, 1.2), (0.25, 0.5))  # ... this wide and high ...
LABEL_DOOR_CLEAR_M = 1.0  # ... its centre this far (per axis) from any door's middle
DOOR_MARGIN_M = 0.15  # a door's distance from the corners of the wall it is in
JITTER_M = 0.004  # per-vertex annotation noise (uniform +-)
REGISTRATION_M = 0.015  # per-room registration offset (uniform +-)
DOOR_NOISE_M = 0.012  # doors beside their line by up to this (uniform +-)
OFF_LINE_M = (0.05, 0.12)  # a door off its line by this much (p = OFF_LINE_P)
OFF_LINE_P = 0.12
OVERSHOOT_M = (0.06, 0.1)  # a door drawn past the corner into the side wall (thin walls)
OVERSHOOT_P = 0.15
STRAY_CLEAR_M = 0.25  # a door in an open passage stops this far from the walls at its ends
LABEL_CLEAR_M = 0.5  # a label box keeps this far from the walls and closets
CLOSET_DOOR_M = 0.5  # closet doors are at most this wide ...
CLOSET_MARGIN_M = 0.05  # ... and this far from the closet's corners
DOUBLE_LEAF_P = 0.08  # a double door annotated as its two leaves
UNFIXABLE_M = (0.25, 0.4)  # a door this far beside any wall: beyond every safe repair
UNFIXABLE_P = 0.05  # per plan
EXTRA_VERTEX_P = 0.35  # an outline edge traced with one intermediate click ...
EXTRA_VERTEX_AT = (0.3, 0.7)  # ... this far along it
PASSAGE_BAND_M = 0.05  # an outline edge this close to an open passage's line (beyond t / 2) runs along it
MIN_PIECE_M = 0.01  # wall pieces left by an open passage shorter than this are not drawn
THICKNESSES = (0.0, 0.0, 0.0, 0.1, 0.12, 0.15, 0.2)
RESOLUTIONS = (0.02, 0.02, 0.01)
JUNCTION_STREAM = 29  # the T-junction cases draw from np.random.default_rng([seed, this])
STUB_P, STUB_M = 0.3, (0.03, 0.13)  # per plan: a stub this long ending in a doorway
STUB_AT = (0.2, 0.8)  # where along the door (a fraction of it)
PARTITION_P, PARTITION_M = 0.3, (0.5, 1.7)  # per plan: a partition this long ending in a doorway ...
PARTITION_END_M = 0.2  # ... at least this far from the door's ends (beyond the checker's 0.15 m trim) ...
MIN_DOOR_M = 0.5  # ... leaving a piece at least this wide (the checker's min_door_m) on one side
LONG_DOOR_P, LONG_DOOR_M = 0.3, (1.5, 5.6)  # per plan: a door this long along one wall piece ...
LONG_PARTITIONS = (1, 3)  # ... across this many partitions, from .. below
THROUGH_P, THROUGH_M = 0.04, (0.2, 0.5)  # per plan: a wall through a doorway, this far on each side
POKE_M = (0.001, 0.003)  # a junction wall's end passes the door's line by this much
JUNCTION_CLEAR_M = 0.25  # a junction wall keeps this far from the other walls and doors
CHECK_TOL = (2, 0.02)  # the checker's end tolerance beyond half the wall: max(2 px, 2 cm) ...
CHECK_SNAP_M = 0.15  # ... and how far --fix moves a door onto its walls
CLEAN_MARGIN_M = 0.004  # a junction's door has its walls this much inside that tolerance
PARALLEL_SIN = 0.087  # sin 5 deg: the checker's "along"
TRIES = 20  # random picks per injected case before it is left out
FACE_PROBE_M = 0.05  # a wall is a room's face when the point this far off its middle is in the room


@dataclasses.dataclass(frozen=True)
class Literal:
    """One plan and what was injected into it (indices into its rooms and doors)."""

    plan: dict[str, Any]
    small_rooms: tuple[int, ...]  # below MIN_ROOM_AREA_M2: --fix drops them from the rooms
    stray_doors: tuple[int, ...]  # over an open passage, no wall along them: --fix drops them
    off_line_doors: tuple[int, ...]  # 5-12 cm beside their wall line: --fix moves them onto it
    overshooting_doors: tuple[int, ...]  # drawn past a corner: --fix trims or snaps them to the wall there
    leaves: tuple[int, ...]  # the two leaves of double doors, in pairs: --fix merges them
    unfixable: str | None  # the defect --fix must leave alone (None: the plan is fixable)
    stubs: tuple[tuple[int, int], ...] = ()  # (wall, door): a stub ending in the doorway, --fix drops it
    partitions: tuple[tuple[int, int], ...] = ()  # (wall, door): a partition ending there, --fix splits the door
    long_doors: tuple[int, ...] = ()  # 1.5-5.6 m doors drawn across partitions (in ``partitions``)


Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 (centre lines)


def _round(v: float, step: float = GRID_M) -> float:
    return round(v / step) * step


def _rooms(rng: np.random.Generator) -> list[Rect]:
    """A guillotine cut of a rectangular footprint into 4-7 rooms."""
    w, h = _round(rng.uniform(*FOOTPRINT_M[0])), _round(rng.uniform(*FOOTPRINT_M[1]))
    rects = [(MARGIN_M, MARGIN_M, MARGIN_M + w, MARGIN_M + h)]
    target = int(rng.integers(*ROOMS))
    while len(rects) < target:
        rects.sort(key=lambda r: (r[2] - r[0]) * (r[3] - r[1]))
        r = rects.pop()
        x0, y0, x1, y1 = r
        vertical = (x1 - x0) >= (y1 - y0)
        side = (x1 - x0) if vertical else (y1 - y0)
        if side < 2 * MIN_SIDE_M:
            rects.append(r)
            break
        cut = _round((x0 if vertical else y0) + side * rng.uniform(*CUT_AT))
        lo, hi = (x0, x1) if vertical else (y0, y1)
        cut = min(max(cut, lo + MIN_SIDE_M), hi - MIN_SIDE_M)
        rects += [(x0, y0, cut, y1), (cut, y0, x1, y1)] if vertical else [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    return rects


@dataclasses.dataclass(frozen=True)
class _Shared:
    """The wall line two rooms share: ``fixed`` coordinate (x for vertical) and ``[a, b]`` along it."""

    i: int
    j: int
    vertical: bool
    fixed: float
    a: float
    b: float


def _shared(rects: list[Rect]) -> list[_Shared]:
    out = []
    for i, r in enumerate(rects):
        for j in range(i + 1, len(rects)):
            s = rects[j]
            for vertical, k in ((True, 0), (False, 1)):
                for p, q in ((r, s), (s, r)):
                    if abs(p[k + 2] - q[k]) < 1e-9:
                        lo, hi = (1, 3) if vertical else (0, 2)
                        a, b = max(p[lo], q[lo]), min(p[hi], q[hi])
                        if b - a > MIN_SHARED_M:
                            out.append(_Shared(i, j, vertical, p[k + 2], a, b))
    return out


def _point(vertical: bool, fixed: float, along: float) -> list[float]:
    return [fixed, along] if vertical else [along, fixed]


def _offset_rectilinear(poly: np.ndarray, d: float) -> np.ndarray:
    """A rectilinear polygon with every edge moved ``d`` inwards."""
    n = len(poly)
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    sign = 1.0 if area > 0 else -1.0
    out = []
    for k in range(n):
        prev, cur, nxt = poly[k - 1], poly[k], poly[(k + 1) % n]
        normals = []
        for a, b in ((prev, cur), (cur, nxt)):
            e = (b - a) / np.hypot(*(b - a))
            normals.append(sign * np.array([-e[1], e[0]]))
        out.append(cur + d * (normals[0] + normals[1]))
    return np.array(out)


def _corner_notch(r: Rect, w: float, h: float, corner: int) -> tuple[np.ndarray, np.ndarray]:
    """Room ``r`` as an L around a ``w x h`` box in its corner ``corner`` (0..3), and the box."""
    x0, y0, x1, y1 = r
    box_x = (x0, x0 + w) if corner in (0, 3) else (x1 - w, x1)
    box_y = (y0, y0 + h) if corner in (0, 1) else (y1 - h, y1)
    box = np.array([[box_x[0], box_y[0]], [box_x[1], box_y[0]], [box_x[1], box_y[1]], [box_x[0], box_y[1]]])
    full = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    c = full[corner]
    inner = [box_x[1] if corner in (0, 3) else box_x[0], box_y[1] if corner in (0, 1) else box_y[0]]
    # Replace the corner by the notch: (along the edge before) -> inner -> (along the edge after).
    before = [c[0], inner[1]] if corner in (0, 2) else [inner[0], c[1]]  # on the edge into the corner
    after = [inner[0], c[1]] if corner in (0, 2) else [c[0], inner[1]]  # on the edge out of it
    ring = full[:corner] + [before, inner, after] + full[corner + 1:]
    return np.array(ring, float), box


def literal_plan(seed: int) -> Literal:
    """The literal plan number ``seed`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    t = float(rng.choice(THICKNESSES))
    res = float(rng.choice(RESOLUTIONS))
    rects = _rooms(rng)
    polys: list[np.ndarray] = [np.array([[r[0], r[1]], [r[2], r[1]], [r[2], r[3]], [r[0], r[3]]]) for r in rects]
    labels = [str(rng.choice(["living", "bedroom", "kitchen", "bath", "hall", "office"])) for _ in rects]
    doors: list[np.ndarray] = []
    kinds: list[str] = []
    openings: list[tuple[bool, float, float, float]] = []  # (vertical, fixed, a, b): no wall drawn there

    def door_on(vertical: bool, fixed: float, a: float, b: float, width: float, kind: str = "door",
                margin: float = DOOR_MARGIN_M) -> None:
        room = b - a - 2 * (margin + t / 2) - width
        start = a + margin + t / 2 + rng.uniform(0, max(room, 0.0))
        end = start + width
        off = rng.uniform(-DOOR_NOISE_M, DOOR_NOISE_M)
        if kind == "door" and t == 0 and rng.random() < OVERSHOOT_P:
            kind = "overshoot"  # from the corner past the side wall
            start, end = a - rng.uniform(*OVERSHOOT_M), a + width
        elif kind == "door" and rng.random() < OFF_LINE_P:
            kind = "off-line"
            off = rng.choice([-1, 1]) * rng.uniform(*OFF_LINE_M)
        p, q = _point(vertical, fixed + off, start), _point(vertical, fixed + off, end)
        if kind == "door" and rng.random() < DOUBLE_LEAF_P:  # one leaf each
            m = _point(vertical, fixed + off, 0.5 * (start + end))
            doors.extend([np.array([p, m]), np.array([m, q])])
            kinds.extend(["leaf", "leaf"])
            return
        doors.append(np.array([p, q]) if rng.random() < 0.5 else np.array([q, p]))
        kinds.append(kind)

    # Doors: a spanning tree of the neighbours (random order), an extra one now and then.
    shared = [s for s in _shared(rects) if s.b - s.a >= DOOR_WIDTH_M[1] + 2 * (DOOR_MARGIN_M + t)]
    order = rng.permutation(len(shared))
    group = list(range(len(rects)))

    def find(k: int) -> int:
        while group[k] != k:
            k = group[k]
        return k

    for k in order:
        s = shared[k]
        joined = find(s.i) != find(s.j)
        if not joined and rng.random() > EXTRA_DOOR_P:
            continue
        group[find(s.i)] = find(s.j)
        width = rng.uniform(*DOOR_WIDTH_M)
        a, b = s.a + DOOR_MARGIN_M + t / 2, s.b - DOOR_MARGIN_M - t / 2
        if joined and t == 0 and rng.random() < PASSAGE_P:  # an open passage: no wall, and a door annotated in it
            openings.append((s.vertical, s.fixed, a, b))
            door_on(s.vertical, s.fixed, a, b, min(width, b - a - 2 * STRAY_CLEAR_M), "stray", STRAY_CLEAR_M - t / 2)
        else:
            door_on(s.vertical, s.fixed, s.a, s.b, width)
    # The entrance, in the footprint's top edge.
    y0 = min(r[1] for r in rects)
    top = [r for r in rects if abs(r[1] - y0) < 1e-9]
    r = top[int(rng.integers(len(top)))]
    door_on(False, y0, r[0], r[2], rng.uniform(*ENTRANCE_WIDTH_M))

    if rng.random() < UNFIXABLE_P:  # one door far beside its wall
        plain = [k for k, v in enumerate(kinds) if v == "door"]
        k = plain[int(rng.integers(len(plain)))]
        d = doors[k][1] - doors[k][0]
        normal = np.array([-d[1], d[0]]) / np.hypot(*d)
        doors[k] = doors[k] + rng.choice([-1, 1]) * rng.uniform(*UNFIXABLE_M) * normal
        kinds[k] = "unfixable"
    # Closets (with a door) and shafts (without) in room corners; label boxes inside rooms.
    extra: list[tuple[np.ndarray, str]] = []
    for k in rng.permutation(len(rects))[: int(rng.integers(*CLOSETS))]:
        w, h = rng.uniform(*CLOSET_M[0]), rng.uniform(*CLOSET_M[1])
        h = min(h, CLOSET_MAX_M2 / w)
        corner = int(rng.integers(4))
        ring, box = _corner_notch(rects[k], w, h, corner)
        if any(np.any(np.all(np.abs(np.asarray(d) - c) < CLOSET_DOOR_CLEAR_M, axis=-1)) for d in doors for c in box):
            continue  # keep clear of the doors already placed near this corner
        polys[k] = ring
        closet = rng.random() < CLOSET_P
        extra.append((box, "closet" if closet else "shaft"))
        if closet:  # the door on the box's side facing the room (its inner vertical side)
            xs = (box[1, 0] if corner in (0, 3) else box[0, 0])
            side = box[2, 1] - box[0, 1]
            door_on(True, xs, box[0, 1], box[2, 1], min(CLOSET_DOOR_M, side - 2 * (CLOSET_MARGIN_M + t / 2)),
                    margin=CLOSET_MARGIN_M)
    for k in range(len(rects)):
        if rng.random() < LABEL_P:
            x0, y0, x1, y1 = rects[k]
            bw = rng.uniform(LABEL_M[0][0], min(LABEL_M[0][1], x1 - x0 - 2 * LABEL_CLEAR_M))
            bh = rng.uniform(*LABEL_M[1])
            cx = rng.uniform(x0 + LABEL_CLEAR_M + bw / 2, x1 - LABEL_CLEAR_M - bw / 2)
            cy = rng.uniform(y0 + LABEL_CLEAR_M + bh / 2, y1 - LABEL_CLEAR_M - bh / 2)
            box = np.array([[cx - bw / 2, cy - bh / 2], [cx + bw / 2, cy - bh / 2],
                            [cx + bw / 2, cy + bh / 2], [cx - bw / 2, cy + bh / 2]])
            near_door = any(np.all(np.abs(0.5 * (d[0] + d[1]) - [cx, cy]) < LABEL_DOOR_CLEAR_M) for d in doors)
            on_closet = any(np.all(box.min(0) < b.max(0) + LABEL_CLEAR_M) and
                            np.all(box.max(0) > b.min(0) - LABEL_CLEAR_M) for b, _ in extra)
            if not (near_door or on_closet):
                extra.append((box, "label"))

    rooms_out, room_labels = [], []
    for poly, label in [(p, lab) for p, lab in zip(polys, labels)] + extra:
        p = _offset_rectilinear(poly, t / 2) if t > 0 and label != "label" else poly
        p = p + rng.uniform(-REGISTRATION_M, REGISTRATION_M, 2)
        p = p + rng.uniform(-JITTER_M, JITTER_M, p.shape)
        rooms_out.append(p)
        room_labels.append(label)

    walls = []
    for p in rooms_out:
        ring = [p[k] for k in range(len(p))]
        for k in range(len(ring)):
            a, b = ring[k], ring[(k + 1) % len(ring)]
            pieces = [(a, b)]
            if rng.random() < EXTRA_VERTEX_P:  # one more click along the edge
                m = a + rng.uniform(*EXTRA_VERTEX_AT) * (b - a)
                pieces = [(a, m), (m, b)]
            for pa, pb in pieces:
                walls += _minus_openings(pa, pb, openings, t)
    small = tuple(k for k, p in enumerate(rooms_out) if _area(p) < MIN_ROOM_AREA_M2)
    big = [p for k, p in enumerate(rooms_out) if k not in small]
    junctions = _Junctions(np.random.default_rng([seed, JUNCTION_STREAM]), walls, doors, big, t,
                           t / 2 + max(CHECK_TOL[0] * res, CHECK_TOL[1]) - CLEAN_MARGIN_M)
    plain = [k for k, v in enumerate(kinds) if v == "door"]
    stubs, partitions, long_doors = junctions.inject(plain)
    through = "unfixable" not in kinds and junctions.through(plain)
    plan = {
        "format": "cf2loc-floorplan", "version": 1, "resolution": res, "wall_thickness": t,
        "walls": [np.round(w, 6).tolist() for w in walls],
        "doors": [np.round(d, 6).tolist() for d in doors],
        "rooms": [{"polygon": np.round(p, 6).tolist(), "label": lab} for p, lab in zip(rooms_out, room_labels)],
    }
    pick = lambda kind: tuple(k for k, v in enumerate(kinds) if v == kind)  # noqa: E731
    unfixable = "door beside any wall" if "unfixable" in kinds else "wall through a door" if through else None
    return Literal(plan, small, pick("stray"), pick("off-line"), pick("overshoot"), pick("leaf"), unfixable,
                   stubs, partitions, long_doors)


def _seg_dist(p: np.ndarray, q: np.ndarray) -> float:
    """Distance between segments ``p`` and ``q`` (0 where they cross)."""
    def side(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    if side(*p, q[0]) * side(*p, q[1]) < 0 and side(*q, p[0]) * side(*q, p[1]) < 0:
        return 0.0
    return min(_point_dist(a, s) for a, s in ((p[0], q), (p[1], q), (q[0], p), (q[1], p)))


def _point_dist(a: np.ndarray, s: np.ndarray) -> float:
    d = s[1] - s[0]
    f = np.clip(float((a - s[0]) @ d) / float(d @ d), 0.0, 1.0)
    return float(np.hypot(*(a - s[0] - f * d)))


def _inside(pt: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd point-in-polygon test."""
    x, y = pt
    a, b = poly, np.roll(poly, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    xs = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(crosses, b[:, 1] - a[:, 1], 1.0)
    return bool(np.sum(crosses & (xs > x)) % 2)


@dataclasses.dataclass
class _Junctions:
    """Injects the T-junction cases into a drawn plan (``walls`` and ``doors`` are extended in
    place). Only into "clean" doors: every wall along them within ``tol`` of their line and
    none across them, so that no other repair moves them off the junction."""

    rng: np.random.Generator
    walls: list[np.ndarray]
    doors: list[np.ndarray]
    rooms: list[np.ndarray]  # the rooms a partition may stand in
    t: float
    tol: float

    def _along(self, door: np.ndarray) -> list[int]:
        """The walls along ``door``: parallel, overlapping it, their line within the checker's
        snap plus ``tol``."""
        u = (door[1] - door[0]) / np.hypot(*(door[1] - door[0]))
        n = np.array([-u[1], u[0]])
        length = float((door[1] - door[0]) @ u)
        out = []
        for j, w in enumerate(self.walls):
            e = w[1] - w[0]
            if abs(float(u[0] * e[1] - u[1] * e[0])) > PARALLEL_SIN * np.hypot(*e):
                continue
            lo, hi = sorted(float((x - door[0]) @ u) for x in w)
            if hi > 0 and lo < length and abs(float((w[0] - door[0]) @ n)) <= CHECK_SNAP_M + self.tol:
                out.append(j)
        return out

    def _clean(self, door: np.ndarray) -> bool:
        """Whether every wall along ``door`` is within ``tol`` of its line and none crosses it."""
        along = self._along(door)
        for j in along:
            w = self.walls[j]
            e = (w[1] - w[0]) / np.hypot(*(w[1] - w[0]))
            if max(abs(float(e[0] * (x - w[0])[1] - e[1] * (x - w[0])[0])) for x in door) > self.tol:
                return False
        return bool(along) and not any(_seg_dist(door, w) == 0.0 for j, w in enumerate(self.walls) if j not in along)

    def _clear(self, wall: np.ndarray, door: int, skip: list[int]) -> bool:
        """Whether ``wall`` keeps ``JUNCTION_CLEAR_M`` from every wall but ``skip`` and every
        door but ``door``, and ends in a room."""
        return (any(_inside(wall[1], r) for r in self.rooms)
                and all(_seg_dist(wall, w) >= JUNCTION_CLEAR_M for j, w in enumerate(self.walls) if j not in skip)
                and all(_seg_dist(wall, d) >= JUNCTION_CLEAR_M for k, d in enumerate(self.doors) if k != door))

    def _cross(self, k: int, at: float, length: tuple[float, float], through: bool = False) -> int | None:
        """A wall across door ``k`` at ``at`` m from its ``[0]`` end, ``length`` long on one side
        (a random one that fits) and past its line by ``POKE_M`` on the other (``through``: by
        ``length`` as well); its index, or ``None`` where neither side fits."""
        d = self.doors[k]
        u = (d[1] - d[0]) / np.hypot(*(d[1] - d[0]))
        n = np.array([-u[1], u[0]])
        p = d[0] + at * u
        reach, back = self.rng.uniform(*length), self.rng.uniform(*(length if through else POKE_M))
        skip = self._along(d)
        for side in self.rng.permutation([-1.0, 1.0]):
            wall = np.stack([p - side * back * n, p + side * reach * n])
            if self._clear(wall, k, skip) and (not through or self._clear(wall[::-1], k, skip)):
                self.walls.append(wall)
                return len(self.walls) - 1
        return None

    def _on_a_door(self, doors: list[int], where: Callable[[float], float | None], length: tuple[float, float],
                   through: bool = False) -> list[tuple[int, int]]:
        """A wall across one of ``doors`` (a random one) at ``where(its length)`` m from its end
        (``None``: not on that door), as :meth:`_cross` draws it: ``[(wall, door)]``, or ``[]``
        after ``TRIES`` misses."""
        for _ in range(TRIES if doors else 0):
            k = doors[int(self.rng.integers(len(doors)))]
            at = where(float(np.hypot(*(self.doors[k][1] - self.doors[k][0]))))
            j = None if at is None else self._cross(k, at, length, through)
            if j is not None:
                return [(j, k)]
        return []

    def _partition_at(self, length: float) -> float | None:
        """``PARTITION_END_M`` or more from one end and ``MIN_DOOR_M`` plus that from the other."""
        room = length - MIN_DOOR_M - 2 * PARTITION_END_M
        if room <= 0:
            return None
        at = PARTITION_END_M + self.rng.uniform(0, room)
        return at if self.rng.random() < 0.5 else length - at

    def inject(self, plain: list[int]) -> tuple[tuple[tuple[int, int], ...], tuple[tuple[int, int], ...],
                                                tuple[int, ...]]:
        """Into the ``plain`` doors, a stub, a partition and a long door across partitions, each
        with its probability: ``(stubs, partitions, long_doors)`` as :class:`Literal` records them."""
        clean = [k for k in plain if self._clean(self.doors[k])]
        draw = self.rng.random(3)
        stubs = self._on_a_door(clean, lambda n: self.rng.uniform(*STUB_AT) * n, STUB_M) if draw[0] < STUB_P else []
        partitions = self._on_a_door(clean, self._partition_at, PARTITION_M) if draw[1] < PARTITION_P else []
        long_doors = []
        for _ in range(TRIES if draw[2] < LONG_DOOR_P else 0):
            k = self._long_door()
            if k is not None:
                long_doors.append(k)
                partitions += self._partitions(k)
                break
        return tuple(stubs), tuple(partitions), tuple(long_doors)

    def _long_door(self) -> int | None:
        """A 1.5-5.6 m door along a random wall piece long enough to hold it (on the wall's
        centre line: half the thickness outside a room's face), or ``None`` where it is not clean."""
        w = self.walls[int(self.rng.integers(len(self.walls)))]
        span = float(np.hypot(*(w[1] - w[0])))
        margin = DOOR_MARGIN_M + self.t / 2 + JUNCTION_CLEAR_M
        if span - 2 * margin < LONG_DOOR_M[0]:
            return None
        u = (w[1] - w[0]) / span
        n = np.array([-u[1], u[0]])
        mid = 0.5 * (w[0] + w[1])
        inward = 1.0 if any(_inside(mid + FACE_PROBE_M * n, r) for r in self.rooms) else -1.0
        length = self.rng.uniform(LONG_DOOR_M[0], min(LONG_DOOR_M[1], span - 2 * margin))
        start = self.rng.uniform(margin, span - margin - length)
        door = np.stack([w[0] + start * u, w[0] + (start + length) * u]) - inward * self.t / 2 * n
        if not self._clean(door) or any(_seg_dist(door, d) < JUNCTION_CLEAR_M for d in self.doors):
            return None
        self.doors.append(door)
        return len(self.doors) - 1

    def _partitions(self, k: int) -> list[tuple[int, int]]:
        """One or two partitions across long door ``k``, ``PARTITION_END_M`` from its ends."""
        length = float(np.hypot(*(self.doors[k][1] - self.doors[k][0])))
        out = []
        for _ in range(int(self.rng.integers(*LONG_PARTITIONS))):
            j = self._cross(k, self.rng.uniform(PARTITION_END_M, length - PARTITION_END_M), PARTITION_M)
            if j is not None:
                out.append((j, k))
        return out

    def through(self, plain: list[int]) -> bool:
        """With ``THROUGH_P``, a wall straight through the middle of one of the clean ``plain``
        doors (rooms on both sides): past every safe repair. Whether it was drawn."""
        if self.rng.random() >= THROUGH_P:
            return False
        clean = [k for k in plain if self._clean(self.doors[k])]
        return bool(self._on_a_door(clean, lambda n: 0.5 * n, THROUGH_M, through=True))


def _area(p: np.ndarray) -> float:
    return abs(0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])))


def _minus_openings(a: np.ndarray, b: np.ndarray, openings, t: float) -> list[np.ndarray]:
    """Segment ``a``-``b`` without the stretches of open passages it runs along (within ``t``)."""
    pieces = [(a, b)]
    for vertical, fixed, lo, hi in openings:
        k = 0 if vertical else 1
        out = []
        for p, q in pieces:
            if max(abs(p[k] - fixed), abs(q[k] - fixed)) > t / 2 + PASSAGE_BAND_M:
                out.append((p, q))
                continue
            j = 1 - k
            s0, s1 = sorted((p[j], q[j]))
            if s1 <= lo or s0 >= hi:
                out.append((p, q))
                continue
            for u, v in ((s0, lo), (hi, s1)):
                if v - u > MIN_PIECE_M:
                    out.append(tuple(p + (x - p[j]) / (q[j] - p[j]) * (q - p) for x in (u, v)))
        pieces = out
    return [np.array([p, q]) for p, q in pieces]


def corpus(n: int = CORPUS_SIZE) -> list[Literal]:
    return [literal_plan(seed) for seed in range(n)]


def write_plans(out: str, n: int, seed: int = 0, fix: bool = False) -> tuple[int, int]:
    """Plans ``seed .. seed + n - 1`` as ``out/plan_SSSS.json`` (``fix``: repaired, those no safe
    repair makes valid left out); the folder appears whole or not at all. ``(written, left out)``."""
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(os.path.abspath(out))}.tmp-", dir=parent)
    written = skipped = 0
    try:
        for s in range(seed, seed + n):
            plan = literal_plan(s).plan
            if fix:
                fp, _ = floorplan_check.repair(Floorplan.from_dict(plan, validate=False))
                fp = floorplan_check.rounded(fp)
                if any(f.severity == floorplan_check.ERROR for f in floorplan_check.find_problems(fp)):
                    skipped += 1
                    continue
                plan = fp.to_dict()
            with open(os.path.join(tmp, f"plan_{s:04d}.json"), "w") as f:
                json.dump(plan, f)
            written += 1
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return written, skipped


@errors.cli
def main(argv: Sequence[str] | None = None) -> int:
    p = errors.ArgumentParser(prog="python -m cf2loc_jax.synthetic.literal",
                              description="Write literal real apartment plans (floorplan JSON).")
    p.add_argument("--out", required=True, help="folder to create (absent or empty)")
    p.add_argument("--plans", type=int, required=True, help="how many")
    p.add_argument("--seed", type=int, default=0, help="the first plan's number")
    p.add_argument("--fix", action="store_true", help="repair them as floorplan check --fix does; drop the unfixable")
    a = p.parse_args(argv)
    if a.plans < 1 or a.seed < 0:
        raise errors.InputError(f"--plans must be >= 1 and --seed >= 0, got {a.plans} and {a.seed}")
    validate.output_dir(a.out, "--out")
    if os.path.isdir(a.out) and os.listdir(a.out):
        raise errors.InputError("--out holds files already: give a new or empty folder", a.out)
    written, skipped = write_plans(a.out, a.plans, a.seed, a.fix)
    left = f" ({skipped} left out: no safe repair makes them valid)" if skipped else ""
    print(f"wrote {written} plans to {a.out}{left}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
