"""Floorplan checker: every problem of a plan at once, and the safe repairs.

``python -m cf2loc_jax.floorplan check PLAN.json [--fix --out FIXED.json]`` (the CLI is
:func:`main`). :func:`find_problems` lists each problem as a :class:`Finding` with its kind, the
place (metres, raster frame) and, where it applies, the distance to what it should touch;
:meth:`cf2loc_jax.floorplan.plan.Floorplan.validate` raises the errors among them and logs the
warnings. :func:`repair` applies the repairs that cannot change what the plan means:

* dropping zero-length walls, doors and windows;
* merging collinear door pieces (one opening drawn as two doors);
* moving a door at most ``CheckConfig.snap_m`` across its line onto the middle of the walls
  along it (a door beside its wall line, or between two drawings of one wall);
* dropping a stub: a wall shorter than ``max(CheckConfig.stub_m, wall_thickness)`` that ends on
  a door's line inside its opening, its other end free (an annotation's wall-thickness artefact);
* trimming a door end drawn at most ``snap_m`` past a wall that crosses it (past the corner);
* splitting a door at a partition that ends on its line inside the opening (a T-junction) into
  the pieces on either side, keeping a piece only if it is at least ``CheckConfig.min_door_m``
  wide and, where some pieces are gaps in the walls and others lie over a wall, only the gaps
  (the door drawn on past the junction over a plain wall);
* snapping a door end that misses its wall by at most ``snap_m`` onto it;
* dropping a door that spans no wall (an annotation over an open passage or in a room);
* dropping rooms below ``CheckConfig.min_room_area_m2`` from the rooms (closets, shafts, label
  boxes: nobody stands in them; their walls stay), unless ``CheckConfig.keep_small_rooms``;
* cutting door gaps (:func:`cf2loc_jax.floorplan.geometry.cut_door_gaps`) out of every wall piece
  under a door: doors must be gaps in the walls.

Every change is one line naming the door, wall or room as the input file numbers it. A plan
that is still invalid after them is not written by the CLI (nothing changes).

The four ways a door can fail to be "on a wall" are told apart: an end that overhangs the end of
the wall it runs along (``end-overhang``) or stops short of the next wall (``end-short``), a door
over an opening with no wall along it (``no-wall``), a door that covers the whole wall piece it
lies on, so that cutting its gap leaves nothing to hold it (``covers-wall``), and a door beside
the wall line (``off-wall-line``). Walls that run through a doorway (``wall-crosses-door``: along
it, or across it: through the opening, or ending on its line, a stub or a partition), a wall
through the opening just beside the door's line, where the gap cut misses it
(``wall-beside-door``), and rooms smaller than ``CheckConfig.min_room_area_m2``
(``room-too-small``: label boxes are not free space) are errors; rooms open to the outside
(``open-to-outside``: rays from them leave the plan) are warnings. Distances are compared with
:data:`cf2loc_jax.floorplan.geometry.ROUNDING_SLACK_M` of slack, so a plan exactly at a tolerance
passes in memory and after the JSON's rounding alike.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from typing import Sequence

import cv2
import numpy as np

from cf2loc_jax.core import errors
from cf2loc_jax.floorplan import geometry as G
from cf2loc_jax.floorplan.geometry import Plan

ERROR, WARNING = "error", "warning"


@dataclasses.dataclass(frozen=True)
class CheckConfig:
    """Tolerances of the checker and the repairs (metres unless named otherwise)."""

    min_room_area_m2: float = 1.0  # smaller rooms are label boxes, not space a camera stands in
    parallel_deg: float = G.PARALLEL_DEG  # a door or window runs along a wall within this angle
    end_tol_m: float = 0.02  # an end may miss its wall by max(this, end_tol_px) beyond half the
    end_tol_px: float = 2.0  # wall thickness (the pre-existing "on a wall" tolerance)
    snap_m: float = 0.15  # --fix moves, trims and snaps doors by at most this much
    stub_m: float = 0.15  # --fix drops a free wall shorter than max(this, wall_thickness) ending in a doorway
    min_door_m: float = 0.5  # a door piece split off at a partition is kept only this wide (a closet door)
    near_m: float = 0.5  # a parallel wall this close makes a door "off the wall line" (else "no wall")
    opening_min_m: float = 0.1  # an opening to the outside narrower than this is a raster artefact
    keep_small_rooms: bool = False  # --fix leaves rooms below min_room_area_m2 (errors) instead of dropping them

    def check(self) -> "CheckConfig":
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, bool) and not (math.isfinite(v) and v >= 0):
                raise errors.InputError(f"{f.name} must be a number >= 0, got {v}")
        return self


@dataclasses.dataclass(frozen=True)
class Finding:
    """One problem: ``kind`` (a short id), ``subject`` ("door 3"), ``at`` (metres) and
    ``distance_m`` (to what it should touch, or how far it is off) where they apply; ``fix``
    says what ``--fix`` does about it (``None``: it cannot)."""

    kind: str
    subject: str
    message: str
    at: tuple[float, float] | None = None
    distance_m: float | None = None
    severity: str = ERROR
    fix: str | None = None

    def text(self) -> str:
        """``subject [at (x, y)]: message [kind; --fix ...]`` (no file, no severity)."""
        where = f" at {_fmt(self.at)}" if self.at is not None else ""
        tail = self.kind + (f"; --fix {self.fix}" if self.fix else "")
        return f"{self.subject}{where}: {self.message} [{tail}]"

    def line(self, path: str | os.PathLike | None = None) -> str:
        head = f"{os.fspath(path)}: " if path is not None else ""
        return f"{head}{self.severity}: {self.text()}"


_fmt = G._fmt


def _within(d: float, tol: float) -> bool:
    return d <= tol + G.ROUNDING_SLACK_M


def touch_tol(fp: Plan, cfg: CheckConfig) -> float:
    """How far a door/window end or line may be from its wall: half the wall plus 2 px / 2 cm."""
    return fp.wall_thickness / 2 + along_tol(fp, cfg)


def along_tol(fp: Plan, cfg: CheckConfig) -> float:
    """How far along the wall line an end may be off: ``max(end_tol_px px, end_tol_m)``."""
    return max(cfg.end_tol_px * fp.resolution, cfg.end_tol_m)


# --------------------------------------------------------------------------- geometry


def _lengths(segs: np.ndarray) -> np.ndarray:
    return np.hypot(*(segs[:, 1] - segs[:, 0]).T) if len(segs) else np.zeros(0)


def _point_seg(p: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``[N]`` from ``p`` to each segment and the nearest points ``[N, 2]``."""
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    dd = np.einsum("ij,ij->i", d, d)
    t = np.einsum("ij,ij->i", p - a, d) / np.where(dd > 0, dd, 1.0)
    q = a + np.clip(np.where(dd > 0, t, 0.0), 0.0, 1.0)[:, None] * d
    return np.hypot(*(p - q).T), q


@dataclasses.dataclass(frozen=True)
class _Along:
    """Segments (walls) seen from one segment ``s`` (a door): unit direction ``u`` of ``s``,
    its length, which walls are parallel, the larger distance of ``s``'s ends from each wall's
    line, and each wall's extent ``[lo, hi]`` along ``s`` (metres from ``s[0]``)."""

    u: np.ndarray
    length: float
    parallel: np.ndarray
    offset: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _along(s: np.ndarray, segs: np.ndarray, parallel_deg: float) -> _Along:
    d = s[1] - s[0]
    length = float(np.hypot(*d))
    u = d / length
    e = segs[:, 1] - segs[:, 0]
    el = _lengths(segs)
    eu = e / np.where(el > 0, el, 1.0)[:, None]
    parallel = (el > 0) & (np.abs(G._cross(u[None], eu)) < math.sin(math.radians(parallel_deg)))
    offset = np.maximum(np.abs(G._cross(eu, s[0] - segs[:, 0])), np.abs(G._cross(eu, s[1] - segs[:, 0])))
    a, b = (segs[:, 0] - s[0]) @ u, (segs[:, 1] - s[0]) @ u
    return _Along(u, length, parallel, offset, np.minimum(a, b), np.maximum(a, b))


@dataclasses.dataclass(frozen=True)
class _Support:
    """How a door/window ``s`` sits on the walls: ``on_line`` (parallel, on its line within the
    tolerance, reaching it), ``covered`` (walls entirely under a door), and for each end the
    distance to the nearest other wall, that wall (index into the walls given) and the point."""

    rel: _Along
    on_line: np.ndarray
    covered: np.ndarray
    end_d: tuple[float, float]
    end_wall: tuple[int, int]
    end_point: tuple[np.ndarray, np.ndarray]


def _support(s: np.ndarray, walls: np.ndarray, tol: float, cfg: CheckConfig, door: bool) -> _Support:
    rel = _along(s, walls, cfg.parallel_deg)
    slack = G.ROUNDING_SLACK_M
    reach = (rel.hi >= -tol - slack) & (rel.lo <= rel.length + tol + slack)
    on_line = rel.parallel & (rel.offset <= tol + slack) & reach
    # Walls that cutting the door's gap removes whole (cut_door_gaps' criterion).
    overlap = np.minimum(rel.hi, rel.length) - np.maximum(rel.lo, 0.0)
    m = G.MIN_SEGMENT_M + slack
    covered = (on_line & (overlap > G.MIN_SEGMENT_M) & (rel.lo >= -m) & (rel.hi <= rel.length + m)) if door \
        else np.zeros(len(walls), bool)
    ds, ws, ps = [], [], []
    for end in s:
        dist, q = _point_seg(end, walls)
        dist = np.where(covered, np.inf, dist)
        j = int(np.argmin(dist)) if len(walls) else -1
        ds.append(float(dist[j]) if j >= 0 else math.inf)
        ws.append(j)
        ps.append(q[j] if j >= 0 else end)
    return _Support(rel, on_line, covered, (ds[0], ds[1]), (ws[0], ws[1]), (ps[0], ps[1]))


def _snap_target(s: np.ndarray, sup: _Support, k: int) -> np.ndarray:
    """End ``k`` of ``s`` moved along ``s`` to the foot of the nearest wall point."""
    t = float((sup.end_point[k] - s[0]) @ sup.rel.u)
    return s[0] + t * sup.rel.u


def _normal(s: np.ndarray) -> np.ndarray:
    d = s[1] - s[0]
    return np.array([-d[1], d[0]]) / np.hypot(*d)


def _signed_offsets(s: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Signed distances ``[N]`` from the middle of ``s`` to each wall's line, along ``_normal(s)``."""
    mid = 0.5 * (s[0] + s[1])
    e = walls[:, 1] - walls[:, 0]
    el = _lengths(walls)
    eu = e / np.where(el > 0, el, 1.0)[:, None]
    foot = walls[:, 0] + np.einsum("ij,ij->i", mid - walls[:, 0], eu)[:, None] * eu
    return (foot - mid) @ _normal(s)


def _reach(rel: _Along, tol: float) -> np.ndarray:
    """Walls whose extent along ``s`` overlaps it or stops within ``tol`` of its ends."""
    slack = G.ROUNDING_SLACK_M
    return (rel.hi >= -tol - slack) & (rel.lo <= rel.length + tol + slack)


def _overlap(rel: _Along) -> np.ndarray:
    """How far each wall's extent runs along ``s`` inside it (negative: apart)."""
    return np.minimum(rel.hi, rel.length) - np.maximum(rel.lo, 0.0)


@dataclasses.dataclass(frozen=True)
class _Door:
    """A door against the walls: its support, the ends that touch no wall (``bad``), the
    parallel walls within ``near_m`` that reach it (``near``: what makes it "off the wall line"
    rather than over "no wall"), the walls through its opening just beside its line, where the
    gap cut misses them (``beside``), and, for a door off its line or beside such a wall, the
    move along its normal onto the middle of the walls along it that puts them all within the
    tolerance (``shift``; ``None`` when none is needed or no move of at most ``snap_m`` does:
    two wall lines, or none)."""

    sup: _Support
    bad: list[int]
    near: np.ndarray
    beside: np.ndarray
    shift: float | None

    @property
    def no_wall(self) -> bool:
        """An end touches no wall and no wall runs along it or near it: it spans no wall."""
        return bool(self.bad) and not self.sup.on_line.any() and not self.near.any()

    @property
    def movable(self) -> bool:
        """Off its line, or beside a wall through its opening, and ``shift`` repairs it."""
        return self.shift is not None


def _near(rel: _Along, tol: float, cfg: CheckConfig) -> np.ndarray:
    return rel.parallel & _reach(rel, tol) & (rel.offset <= cfg.near_m)


def _door(s: np.ndarray, walls: np.ndarray, tol: float, along: float, cfg: CheckConfig,
          inner_ends: frozenset[int] = frozenset(), try_move: bool = True) -> _Door:
    """:class:`_Door` of door ``s``; ``inner_ends`` are ends that meet another piece of the same
    opening (a split door), not a wall. ``try_move=False`` leaves ``shift`` out."""
    sup = _support(s, walls, tol, cfg, door=True)
    rel, slack = sup.rel, G.ROUNDING_SLACK_M
    bad = [k for k in (0, 1) if not _within(sup.end_d[k], tol) and k not in inner_ends]
    off = _signed_offsets(s, walls)
    band = rel.parallel & (np.abs(off) <= cfg.snap_m + tol + slack)
    beside = band & (rel.offset > tol + slack) & (_overlap(rel) > along + slack) if sup.on_line.any() \
        else np.zeros(len(walls), bool)
    near = _near(rel, tol, cfg)
    shift = None
    lines = band & _reach(rel, tol)
    off_line = bool(bad) and not sup.on_line.any() and near.any()
    if try_move and (off_line or beside.any()) and lines.any():
        # The moves that put every wall along it within the tolerance, at most snap_m: the one
        # nearest the middle of the walls (a thick wall's centre line). It repairs the door
        # only if the moved door has them all on its line and no other wall beside it.
        lo, hi = float(off[lines].min()), float(off[lines].max())
        first, last = max(hi - tol, -cfg.snap_m), min(lo + tol, cfg.snap_m)
        move = min(max(0.5 * (lo + hi), first), last)
        after = _door(s + move * _normal(s), walls, tol, along, cfg, inner_ends, try_move=False)
        if first <= last + slack and after.sup.on_line[lines].all() and not after.beside.any():
            shift = move
    return _Door(sup, bad, near, beside, shift)


def _crossing_points(s: np.ndarray, st: _Door, walls: np.ndarray, along: float, tol: float) -> list[tuple[int, float]]:
    """Walls (positions) that cross door ``s`` at an angle, with the distance ``t`` from its
    ``s[0]`` end: those farther than ``along`` from both ends, and not the wall an overhanging
    end runs past (reported as the overhang)."""
    rel, sup = st.sup.rel, st.sup
    out = []
    for j in np.nonzero(~rel.parallel)[0]:
        w = walls[j]
        if not G.segments_intersect(s, w):
            continue
        e = w[1] - w[0]
        den = G._cross(rel.u, e)
        if abs(den) < 1e-12:
            continue
        t = float(G._cross(w[0] - s[0], e) / den)
        at = s[0] + t * rel.u
        past = any(np.hypot(*(at - s[k])) <= sup.end_d[k] + tol for k in st.bad)
        if along < t < rel.length - along and not past:
            out.append((int(j), t))
    return out


def _trim_span(st: _Door, crossings: list[tuple[int, float]], cfg: CheckConfig) -> tuple[float, float]:
    """The stretch ``[lo, hi]`` (metres from ``s[0]``) of the door left when each end drawn at
    most ``snap_m`` past a crossing wall is trimmed to it."""
    length, slack = st.sup.rel.length, G.ROUNDING_SLACK_M
    lo, hi = 0.0, length
    for _, t in crossings:
        if t <= length / 2 and t <= cfg.snap_m + slack:
            lo = max(lo, t)
        elif t > length / 2 and length - t <= cfg.snap_m + slack:
            hi = min(hi, t)
    return lo, hi


def stub_len(fp: Plan, cfg: CheckConfig) -> float:
    """Walls shorter than this that end in a doorway are stubs: ``max(stub_m, wall_thickness)``."""
    return max(cfg.stub_m, fp.wall_thickness)


@dataclasses.dataclass(frozen=True)
class _Crossing:
    """A wall across a door's opening: its position ``wall`` in the walls, the distance ``t``
    from the door's ``s[0]``, whether it ends on the door's line (``tee``: a T-junction, not a
    wall through the doorway) and whether it is a ``stub`` (a tee shorter than
    :func:`stub_len` whose other end touches no wall but those along the door)."""

    wall: int
    t: float
    tee: bool
    stub: bool


def _classify(s: np.ndarray, st: _Door, walls: np.ndarray, along: float, tol: float,
              stub: float) -> list[_Crossing]:
    """The walls crossing door ``s`` (:func:`_crossing_points`), told apart."""
    slack = G.ROUNDING_SLACK_M
    rel = st.sup.rel
    on_line = rel.parallel & (rel.offset <= tol + slack)  # the door's own walls
    out = []
    for j, t in _crossing_points(s, st, walls, along, tol):
        w = walls[j]
        off = np.abs((w - s[0]) @ _normal(s))
        near = int(np.argmin(off))
        tee = bool(off[near] <= tol + slack)
        short = tee and float(np.hypot(*(w[1] - w[0]))) < stub
        others = ~on_line
        others[j] = False
        free = short and not (_point_seg(w[1 - near], walls[others])[0] <= tol + slack).any()
        out.append(_Crossing(j, t, tee, free))
    return out


def _ways(crossings: list[_Crossing]) -> list[tuple[int, float]]:
    """The crossings that stay once the stubs are dropped, as ``(wall, t)``."""
    return [(c.wall, c.t) for c in crossings if not c.stub]


@dataclasses.dataclass(frozen=True)
class _Piece:
    """A stretch ``[lo, hi]`` (metres from ``s[0]``) of a door split at its partitions, and why
    ``--fix`` drops it (``None``: kept)."""

    lo: float
    hi: float
    drop: str | None


def _split(st: _Door, crossings: list[_Crossing], span: tuple[float, float], cfg: CheckConfig,
           along: float) -> list[_Piece]:
    """The pieces of door stretch ``span`` between the partitions that end on its line inside
    it (none: no such partition). A piece narrower than ``min_door_m`` is dropped (no door
    fits there), and where some pieces are gaps in the walls and others lie over a wall, the
    latter are (the door drawn on past the junction over a plain wall)."""
    lo, hi = span
    cuts = sorted({c.t for c in crossings if c.tee and not c.stub and lo < c.t < hi})
    if not cuts:
        return []
    rel, slack = st.sup.rel, G.ROUNDING_SLACK_M
    bounds = [lo, *cuts, hi]
    stretches = list(itertools.pairwise(bounds))
    wide = [b - a >= cfg.min_door_m - slack for a, b in stretches]
    walled = [bool((st.sup.on_line & (np.minimum(rel.hi, b) - np.maximum(rel.lo, a) > along + slack)).any())
              for a, b in stretches]
    gaps = any(w and not v for w, v in zip(wide, walled))
    out = []
    for (a, b), w, v in zip(stretches, wide, walled):
        why = (f"narrower than the {cfg.min_door_m:g} m minimum door" if not w else
               "over a plain wall, where the rest of the door is a gap" if gaps and v else None)
        out.append(_Piece(a, b, why))
    return out


def _opening_gap(a: np.ndarray, b: np.ndarray, walls: np.ndarray, tol: float, cfg: CheckConfig) -> float | None:
    """How far apart doors ``a`` and ``b`` are when they are pieces of one opening (on one
    line, at most ``tol`` apart, and no wall crosses that line where they meet: a partition
    between them makes them two doors), else ``None``."""
    rel = _along(a, b[None], cfg.parallel_deg)
    lo, hi = float(rel.lo[0]), float(rel.hi[0])
    gap = max(lo - rel.length, -hi)
    if not (rel.parallel[0] and rel.offset[0] <= tol + G.ROUNDING_SLACK_M and gap <= tol):
        return None
    meet = sorted((rel.length, lo) if lo + hi >= rel.length else (hi, 0.0))
    pad = max(tol, G.MIN_SEGMENT_M)
    join = np.stack([a[0] + (meet[0] - pad) * rel.u, a[0] + (meet[1] + pad) * rel.u])
    across = ~_along(join, walls, cfg.parallel_deg).parallel
    return None if any(G.segments_intersect(join, w) for w in walls[across]) else max(gap, 0.0)


# --------------------------------------------------------------------------- checks


def find_problems(fp: Plan, cfg: CheckConfig = CheckConfig()) -> list[Finding]:
    """Every problem of ``fp`` (errors and warnings), in the order walls, doors, windows, rooms,
    free space, openings to the outside."""
    out: list[Finding] = []
    res, t = fp.resolution, fp.wall_thickness
    if not (math.isfinite(res) and res > 0):
        return [Finding("resolution", "plan", f"resolution must be a positive number, got {res}")]
    if not (math.isfinite(t) and 0 <= t <= max(fp.width_m, fp.height_m)):  # (1e300 would overflow the renderer)
        return [Finding("wall-thickness", "plan", f"wall_thickness must be >= 0 and within the raster, got {t}")]
    if not (1 <= fp.width_px <= G.MAX_RASTER_PX and 1 <= fp.height_px <= G.MAX_RASTER_PX):
        # Everything else is measured against the raster: a resolution typo would flag it all.
        return [Finding("raster-size", "plan", f"raster of {fp.width_px} x {fp.height_px} px is outside "
                                               f"1..{G.MAX_RASTER_PX} px (resolution {res} m/px)")]
    extent = np.array([fp.width_m, fp.height_m])
    pts = np.concatenate([fp.walls.reshape(-1, 2), fp.doors.reshape(-1, 2), fp.windows.reshape(-1, 2)]
                         + [r.reshape(-1, 2) for r in fp.rooms if r.ndim == 2 and r.shape[-1] == 2])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) and not np.any(np.all((pts >= 0) & (pts <= extent), axis=1)):
        # Nothing lies inside: one line about the raster (a typo), not one per wall.
        hi = pts.max(axis=0)
        return [Finding("raster-size", "plan", f"the geometry reaches {_fmt(hi)} m but the {fp.width_px} x "
                        f"{fp.height_px} px raster at {res:g} m/px covers {extent[0]:.3f} x {extent[1]:.3f} m "
                        "(a resolution or raster size typo?)", distance_m=float(np.max(hi - extent)))]
    usable: dict[str, np.ndarray] = {}
    all_finite = True
    for kind, segs in (("wall", fp.walls), ("door", fp.doors), ("window", fp.windows)):
        ok = np.ones(len(segs), bool)
        for i, s in enumerate(segs):
            if not np.all(np.isfinite(s)):
                out.append(Finding("non-finite", f"{kind} {i}", "has a non-finite coordinate"))
                ok[i] = all_finite = False
                continue
            length = float(np.hypot(*(s[1] - s[0])))
            if length < G.MIN_SEGMENT_M:
                out.append(Finding("zero-length", f"{kind} {i}", f"has zero length ({length:.2g} m)",
                                   tuple(s[0]), length, fix="drops it"))
                ok[i] = False
                continue
            over = float(max(np.max(-s), np.max(s - extent)))
            if over > 0:
                out.append(Finding("outside-raster", f"{kind} {i} {_fmt(s[0])}-{_fmt(s[1])}",
                                   f"lies {over:.3f} m outside the {extent[0]:.2f} x {extent[1]:.2f} m raster",
                                   distance_m=over))
        usable[kind] = np.nonzero(ok)[0]
    if len(fp.walls) == 0:
        out.append(Finding("no-walls", "plan", "no walls"))
    out += _opening_problems(fp, cfg, usable)
    rooms_ok, _, room_findings = _room_problems(fp, cfg, extent)
    out += room_findings
    all_finite &= all(np.all(np.isfinite(r)) for r in fp.rooms)
    if all_finite:
        out += _free_space_problems(fp, cfg, rooms_ok)
    return out


def _room_name(fp: Plan, i: int) -> str:
    label = fp.room_labels[i] if len(fp.room_labels) == len(fp.rooms) else ""
    return f"room {i}" + (f" ({label})" if label else "")


def _room_problems(fp: Plan, cfg: CheckConfig,
                   extent: np.ndarray) -> tuple[list[int], list[tuple[int, float]], list[Finding]]:
    """Rooms that hold free space, simple rooms below the minimum area with their areas (what
    ``--fix`` drops from the rooms), and the findings."""
    out: list[Finding] = []
    if fp.room_labels and len(fp.room_labels) != len(fp.rooms):
        out.append(Finding("room-labels", "plan", f"{len(fp.room_labels)} room labels for {len(fp.rooms)} rooms"))
    if not fp.rooms:
        out.append(Finding("no-rooms", "plan", "no free space: the floorplan has no rooms"))
    good, small = [], []
    drop = None if cfg.keep_small_rooms else "drops it from the rooms (its walls stay)"
    for i, poly in enumerate(fp.rooms):
        name = _room_name(fp, i)
        if poly.ndim != 2 or poly.shape[0] < 3 or poly.shape[1] != 2:
            out.append(Finding("room-vertices", name, "needs at least 3 vertices"))
            continue
        if not np.all(np.isfinite(poly)):
            out.append(Finding("non-finite", name, "has a non-finite coordinate"))
            continue
        over = float(max(np.max(-poly), np.max(poly - extent)))
        if over > 0:
            out.append(Finding("outside-raster", name, f"lies {over:.3f} m outside the {extent[0]:.2f} x "
                                                       f"{extent[1]:.2f} m raster", distance_m=over))
        edges = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
        if np.any(edges < G.MIN_SEGMENT_M):
            k = int(np.argmin(edges))
            out.append(Finding("room-repeated-vertex", name, f"repeats vertex {k}", tuple(poly[k])))
            continue
        bad = G.polygon_self_intersection(poly)
        if bad is not None:
            out.append(Finding("room-self-intersecting", name, f"is self-intersecting (edges {bad[0]} and {bad[1]})",
                               tuple(poly[bad[0]])))
            continue
        area = abs(G.polygon_area(poly))
        centre = tuple(poly.mean(axis=0))
        if area < cfg.min_room_area_m2:
            small.append((i, area))
        if area < 1e-6:
            out.append(Finding("room-zero-area", name, "has zero area", centre, fix=drop))
        elif area < cfg.min_room_area_m2:
            out.append(Finding("room-too-small", name, f"has {area:.2f} m² of floor, below the "
                               f"{cfg.min_room_area_m2:g} m² minimum (min_room_area_m2; a label box, not a room?)",
                               centre, fix=drop))
        else:
            good.append(i)
    return good, small, out


def _opening_problems(fp: Plan, cfg: CheckConfig, usable: dict[str, np.ndarray]) -> list[Finding]:
    """Doors and windows against the walls; walls against the doors."""
    wi = usable["wall"]
    walls = fp.walls[wi]
    tol, along, stub = touch_tol(fp, cfg), along_tol(fp, cfg), stub_len(fp, cfg)
    out: list[Finding] = []
    doors = fp.doors
    # Collinear door pieces: one opening drawn as several doors.
    inner: set[tuple[int, int]] = set()
    di = usable["door"]
    for a_pos, i in enumerate(di):
        for j in map(int, di[a_pos + 1:]):
            g = _opening_gap(doors[i], doors[j], walls, tol, cfg)
            if g is None:
                continue
            out.append(Finding("split-door", f"doors {i} and {j}",
                               f"are pieces of one opening on one line ({g:.3f} m apart)",
                               tuple(doors[j][0]), g, fix="merges them"))
            for m, n in ((i, j), (j, i)):
                for e in (0, 1):
                    if _within(G.point_segment_distance(doors[m][e], doors[n]), tol):
                        inner.add((m, e))
    if len(walls) == 0:
        return out
    for i in di:
        s = doors[i]
        st = _door(s, walls, tol, along, cfg, frozenset(e for e in (0, 1) if (i, e) in inner))
        name = f"door {i} {_fmt(s[0])}-{_fmt(s[1])}"
        out += _crossings(name, s, st, walls, wi, along, tol, stub, cfg)
        if st.sup.covered.any():
            continue  # reported with the covered wall
        out += _beside(name, s, st, walls, wi, tol)
        if st.bad:
            out.append(_not_on_wall("door", name, s, st.sup, st.bad, wi, tol, cfg, st))
    for i in usable["window"]:
        s = fp.windows[i]
        sup = _support(s, walls, tol, cfg, door=False)
        bad = [k for k in (0, 1) if not _within(sup.end_d[k], tol)]
        if bad:
            out.append(_not_on_wall("window", f"window {i} {_fmt(s[0])}-{_fmt(s[1])}", s, sup, bad, wi, tol, cfg))
    return out


def _not_on_wall(kind: str, name: str, s: np.ndarray, sup: _Support, bad: list[int], wi: np.ndarray, tol: float,
                 cfg: CheckConfig, door: _Door | None = None) -> Finding:
    """Why a door/window whose ends ``bad`` touch no wall is not on one (``door``: its state,
    which says what ``--fix`` can do)."""
    rel = sup.rel
    mid = tuple(0.5 * (s[0] + s[1]))
    head = "is not on a wall: "
    if not sup.on_line.any():
        near = _near(rel, tol, cfg)
        if near.any():
            j = int(np.argmin(np.where(near, rel.offset, np.inf)))
            fix = f"moves it {abs(door.shift):.3f} m onto the line" if door is not None and door.movable else None
            return Finding("off-wall-line", name, head + f"it runs {rel.offset[j]:.3f} m off the line of wall "
                           f"{wi[j]} (tolerance {tol:.3f} m)", mid, float(rel.offset[j]), fix=fix)
        d = [sup.end_d[k] for k in (0, 1)]
        return Finding("no-wall", name, head + "no wall runs along it (a door over an opening with no wall?); "
                       f"its ends are {d[0]:.3f} m and {d[1]:.3f} m from the nearest wall "
                       f"(tolerance {tol:.3f} m)", mid, max(d), fix="drops the door" if door is not None else None)
    k = max(bad, key=lambda e: sup.end_d[e])
    d, j, end = sup.end_d[k], int(wi[sup.end_wall[k]]), s[k]
    # Overhang: the nearest wall point lies back inside the door (it is too long at this end);
    # short: it lies beyond the end (the door stops before it reaches its wall).
    t = float((sup.end_point[k] - s[0]) @ rel.u)
    overhang = t < rel.length if k == 1 else t > 0
    fix = f"snaps it onto wall {j}" if kind == "door" and _within(d, cfg.snap_m) else None
    more = f" (and end {_fmt(s[1 - k])} {sup.end_d[1 - k]:.3f} m)" if len(bad) == 2 else ""
    if overhang:
        return Finding("end-overhang", name, head + f"its end {_fmt(end)} overhangs the end of wall {j} by "
                       f"{d:.3f} m (tolerance {tol:.3f} m){more}", tuple(end), d, fix=fix)
    return Finding("end-short", name, head + f"its end {_fmt(end)} stops {d:.3f} m short of wall {j} "
                   f"(tolerance {tol:.3f} m){more}", tuple(end), d, fix=fix)


def _beside(name: str, s: np.ndarray, st: _Door, walls: np.ndarray, wi: np.ndarray, tol: float) -> list[Finding]:
    """Walls through a door's opening just beside its line: the gap cut misses them, so they
    close the doorway in the raster."""
    rel = st.sup.rel
    overlap = _overlap(rel)
    fix = f"moves the door {abs(st.shift):.3f} m onto the middle of its walls" if st.movable else None
    hint = "" if fix else " (two drawings of one wall, farther apart than the tolerance?)"
    out = []
    for j in np.nonzero(st.beside)[0]:
        at = s[0] + rel.u * (max(float(rel.lo[j]), 0.0) + overlap[j] / 2)
        out.append(Finding("wall-beside-door", f"wall {wi[j]}", f"runs {overlap[j]:.3f} m through {name} "
                           f"{rel.offset[j]:.3f} m beside its line (tolerance {tol:.3f} m): the door's gap is not "
                           f"cut in it, so it closes the doorway{hint}", tuple(at), float(rel.offset[j]), fix=fix))
    return out


def _crossings(name: str, s: np.ndarray, st: _Door, walls: np.ndarray, wi: np.ndarray,
               along: float, tol: float, stub: float, cfg: CheckConfig) -> list[Finding]:
    """Walls that run through a door's opening (doors must be gaps); ``stub``: :func:`stub_len`."""
    out = []
    sup, bad = st.sup, st.bad
    rel = sup.rel
    k = max(bad, key=lambda e: sup.end_d[e]) if bad else -1
    for j in np.nonzero(sup.covered)[0]:
        w = walls[j]
        length = float(np.hypot(*(w[1] - w[0])))
        alone = ""
        if bad:
            alone = (f"; once the gap is cut nothing holds the door: its end {_fmt(s[k])} is "
                     f"{sup.end_d[k]:.3f} m from any other wall (tolerance {tol:.3f} m)")
        out.append(Finding("covers-wall", f"wall {wi[j]}", f"lies entirely under {name} ({length:.3f} m; doors "
                           f"must be gaps){alone}", tuple(0.5 * (w[0] + w[1])), sup.end_d[k] if bad else None,
                           fix=None if bad else "removes it"))
    crossings = _classify(s, st, walls, along, tol, stub)
    lo, hi = _trim_span(st, _ways(crossings), cfg)
    pieces = _split(st, crossings, (lo, hi), cfg, along)
    kept = [p for p in pieces if p.drop is None]
    overlap = _overlap(rel)
    slack = G.ROUNDING_SLACK_M
    for j in np.nonzero(sup.on_line & ~sup.covered & (overlap > along + slack))[0]:
        t0 = max(float(rel.lo[j]), 0.0)
        at = s[0] + rel.u * (t0 + overlap[j] / 2)
        # A wall only under pieces a split drops (a plain wall the door was drawn on over) stays.
        under = not kept or any(min(float(rel.hi[j]), p.hi) - max(float(rel.lo[j]), p.lo) > along + slack
                                for p in kept)
        out.append(Finding("wall-crosses-door", f"wall {wi[j]}", f"runs {overlap[j]:.3f} m through {name} "
                           "(doors must be gaps in the walls)", tuple(at), float(overlap[j]),
                           fix="cuts the gap" if under else "drops the door's piece over it (a plain wall)"))
    for c in crossings:
        w = walls[c.wall]
        length = float(np.hypot(*(w[1] - w[0])))
        trimmed = (c.t <= lo or c.t >= hi) and hi - lo > G.MIN_SEGMENT_M
        if c.stub:
            what, fix = f"a {length:.3f} m stub ending on its line", "drops the stub"
        elif trimmed:
            what, fix = "", "trims the door's end to it"
        elif c.tee:
            what = f"a {length:.3f} m partition ending on its line"
            fix = "splits the door at it" if kept else None
            what += "" if kept else f" with no piece at least {cfg.min_door_m:g} m wide beside it"
        else:
            what, fix = "running through the doorway", None
        out.append(Finding("wall-crosses-door", f"wall {wi[c.wall]}", f"crosses {name} {c.t:.3f} m from its end"
                           f"{', ' + what if what else ''} (doors must be gaps in the walls)",
                           tuple(s[0] + c.t * rel.u), min(c.t, rel.length - c.t), fix=fix))
    return out


def _free_space_problems(fp: Plan, cfg: CheckConfig, rooms_ok: list[int]) -> list[Finding]:
    """No free space (an error) and rooms open to the outside (warnings)."""
    gray = G.render_gray(fp)
    room_px = G.polygon_mask([fp.rooms[i] for i in rooms_ok], fp.resolution, fp.height_px, fp.width_px)
    free = room_px & (gray == 255)
    if not free.any():
        if not rooms_ok:
            return []  # no rooms, or every room has its own error already
        return [Finding("no-free-space", "plan", "no free space: the rooms cover no pixel that is not a wall")]
    return _open_to_outside(fp, cfg, gray, room_px, rooms_ok)


def _open_to_outside(fp: Plan, cfg: CheckConfig, gray: np.ndarray, room_px: np.ndarray,
                     rooms_ok: list[int]) -> list[Finding]:
    """Openings through which the white region of a room reaches the raster's border: rays cast
    from the room through them leave the plan (and hit the range cap)."""
    white = (gray == 255).astype(np.uint8)
    _, comp = cv2.connectedComponents(white, connectivity=4)  # rays step 4-connected, like this fill
    border = np.unique(np.concatenate([comp[0], comp[-1], comp[:, 0], comp[:, -1]]))
    outside = np.isin(comp, border[border > 0])
    leak_in, leak_out = outside & room_px, outside & ~room_px
    if not leak_in.any():
        return []
    # The doorway: room pixels of a leaking region next to a non-room pixel of it.
    nb = np.zeros_like(leak_out)
    nb[1:] |= leak_out[:-1]
    nb[:-1] |= leak_out[1:]
    nb[:, 1:] |= leak_out[:, :-1]
    nb[:, :-1] |= leak_out[:, 1:]
    edge = (leak_in & nb).astype(np.uint8)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(edge, connectivity=8)
    out = []
    res = fp.resolution
    for g in range(1, n):
        size_m = max(stats[g, cv2.CC_STAT_WIDTH], stats[g, cv2.CC_STAT_HEIGHT]) * res
        if size_m < cfg.opening_min_m:
            continue
        at = (cent[g] + 0.5) * res
        rooms = [i for i in rooms_ok if G.polygon_mask([fp.rooms[i]], res, fp.height_px, fp.width_px)[lab == g].any()]
        who = ", ".join(_room_name(fp, i) for i in rooms) or "a room"
        out.append(Finding("open-to-outside", who, f"is open to the outside through a {size_m:.2f} m opening: "
                           "rays through it leave the plan (an entrance or balcony left open, or a door that "
                           "reaches into a wall's body?)", tuple(at), severity=WARNING))
    return out


# --------------------------------------------------------------------------- repairs


@dataclasses.dataclass(frozen=True)
class _Work:
    """A plan under repair, with the input file's number of each of its walls and doors (so
    that every change names them as the user's file does)."""

    fp: Plan
    wall_ids: tuple[int, ...]
    door_ids: tuple[int, ...]

    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """The walls the doors are measured against (finite, not zero-length), their positions."""
        w = self.fp.walls
        ok = np.all(np.isfinite(w), axis=(1, 2)) & (_lengths(w) >= G.MIN_SEGMENT_M)
        return w[ok], np.nonzero(ok)[0]

    def wall_name(self, positions: np.ndarray, k: int | np.ndarray) -> str:
        ks = np.atleast_1d(k)
        names = [str(self.wall_ids[positions[j]]) for j in ks]
        return ("wall " if len(names) == 1 else "walls ") + ", ".join(names)

    def doors(self) -> list[tuple[int, np.ndarray]]:
        """(position, segment) of the doors that can be measured (finite, not zero-length)."""
        return [(k, s) for k, s in enumerate(self.fp.doors)
                if np.all(np.isfinite(s)) and np.hypot(*(s[1] - s[0])) >= G.MIN_SEGMENT_M]

    def without_walls(self, drop: set[int]) -> _Work:
        """The plan less the walls at positions ``drop`` (of ``fp.walls``)."""
        keep = [j for j in range(len(self.fp.walls)) if j not in drop]
        return dataclasses.replace(self, fp=dataclasses.replace(self.fp, walls=self.fp.walls[keep].reshape(-1, 2, 2)),
                                   wall_ids=tuple(self.wall_ids[j] for j in keep))

    def with_doors(self, doors: np.ndarray, ids: Sequence[int] | None = None) -> "_Work":
        return dataclasses.replace(self, fp=dataclasses.replace(self.fp, doors=np.asarray(doors).reshape(-1, 2, 2)),
                                   door_ids=self.door_ids if ids is None else tuple(ids))


def _drop_zero_length(fp: Plan, changes: list[str]) -> _Work:
    kept, ids = {}, {}
    for kind, name in (("wall", "walls"), ("door", "doors"), ("window", "windows")):
        segs = getattr(fp, name)
        zero = np.all(np.isfinite(segs), axis=(1, 2)) & (_lengths(segs) < G.MIN_SEGMENT_M)
        for i in np.nonzero(zero)[0]:
            changes.append(f"dropped zero-length {kind} {i} at {_fmt(segs[i][0])}")
        kept[name] = segs[~zero].reshape(-1, 2, 2)
        ids[name] = tuple(int(i) for i in np.nonzero(~zero)[0])
    return _Work(dataclasses.replace(fp, **kept), ids["walls"], ids["doors"])


def _merge_split_doors(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    tol = touch_tol(work.fp, cfg)
    walls, _ = work.walls()
    doors, ids = list(work.fp.doors), list(work.door_ids)
    merged = True
    while merged:
        merged = False
        for a in range(len(doors)):
            for b in range(a + 1, len(doors)):
                if _opening_gap(doors[a], doors[b], walls, tol, cfg) is not None:
                    rel = _along(doors[a], np.asarray(doors[b])[None], cfg.parallel_deg)
                    lo, hi = min(0.0, float(rel.lo[0])), max(rel.length, float(rel.hi[0]))
                    new = np.stack([doors[a][0] + lo * rel.u, doors[a][0] + hi * rel.u])
                    changes.append(f"merged door pieces: door {ids[a]} {_fmt(doors[a][0])}-{_fmt(doors[a][1])} "
                                   f"and door {ids[b]} {_fmt(doors[b][0])}-{_fmt(doors[b][1])} into one "
                                   f"{hi - lo:.3f} m door (door {ids[a]})")
                    doors[a] = new
                    del doors[b], ids[b]
                    merged = True
                    break
            if merged:
                break
    return work.with_doors(np.asarray(doors), ids)


def _move_doors_onto_line(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Doors off their wall line, or beside a wall through their opening: onto the middle of
    the walls along them (at most ``snap_m``), where the gap cut reaches them all."""
    fp = work.fp
    walls, wi = work.walls()
    tol, along = touch_tol(fp, cfg), along_tol(fp, cfg)
    doors = np.array(fp.doors)
    for k, s in work.doors():
        if len(walls) == 0:
            break
        st = _door(s, walls, tol, along, cfg)
        if not st.movable:
            continue
        doors[k] = s + st.shift * _normal(s)
        lines = st.sup.rel.parallel & _reach(st.sup.rel, tol)
        moved = _along(doors[k], walls, cfg.parallel_deg)
        onto = np.nonzero(lines & (moved.offset <= tol + G.ROUNDING_SLACK_M))[0]
        changes.append(f"moved door {work.door_ids[k]} {_fmt(s[0])}-{_fmt(s[1])} {abs(st.shift):.3f} m across "
                       f"its line onto {work.wall_name(wi, onto)}")
    return work.with_doors(doors)


def _drop_stubs(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Stubs (walls shorter than :func:`stub_len` ending on a door's line inside its opening,
    the other end free): an annotation's wall-thickness artefact, not a wall."""
    fp = work.fp
    walls, wi = work.walls()
    tol, along, stub = touch_tol(fp, cfg), along_tol(fp, cfg), stub_len(fp, cfg)
    drop: set[int] = set()
    for k, s in work.doors():
        if len(walls) == 0:
            break
        st = _door(s, walls, tol, along, cfg)
        for c in _classify(s, st, walls, along, tol, stub):
            j = int(wi[c.wall])
            if c.stub and j not in drop:
                drop.add(j)
                w = walls[c.wall]
                changes.append(f"dropped {work.wall_name(wi, c.wall)} {_fmt(w[0])}-{_fmt(w[1])} "
                               f"({np.hypot(*(w[1] - w[0])):.3f} m): a stub ending on door {work.door_ids[k]}'s "
                               f"line inside its opening, shorter than {stub:.3f} m (stub_m or the wall thickness)")
    return work.without_walls(drop)


def _trim_door_ends(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Door ends drawn at most ``snap_m`` past a wall that crosses the door: cut back to it."""
    fp = work.fp
    walls, wi = work.walls()
    tol, along = touch_tol(fp, cfg), along_tol(fp, cfg)
    doors = np.array(fp.doors)
    for k, s in work.doors():
        if len(walls) == 0:
            break
        st = _door(s, walls, tol, along, cfg)
        crossings = _crossing_points(s, st, walls, along, tol)
        lo, hi = _trim_span(st, crossings, cfg)
        if (lo, hi) == (0.0, st.sup.rel.length) or hi - lo <= G.MIN_SEGMENT_M:
            continue
        u = st.sup.rel.u
        new = np.stack([s[0] + lo * u, s[0] + hi * u])
        for e, t in ((0, lo), (1, hi)):
            if not np.array_equal(new[e], s[e]):
                j = min(crossings, key=lambda c: abs(c[1] - t))[0]
                changes.append(f"trimmed door {work.door_ids[k]}'s end {_fmt(s[e])} to {_fmt(new[e])} "
                               f"({np.hypot(*(new[e] - s[e])):.3f} m, where {work.wall_name(wi, j)} crosses it)")
        doors[k] = new
    return work.with_doors(doors)


def _split_doors_at_partitions(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Doors drawn across a T-junction: cut at each partition that ends on the door's line
    inside the opening, into the pieces :func:`_split` keeps (in the door's place, with its
    number); a door none of whose pieces is kept stays whole (an error)."""
    fp = work.fp
    walls, wi = work.walls()
    tol, along, stub = touch_tol(fp, cfg), along_tol(fp, cfg), stub_len(fp, cfg)
    measured = dict(work.doors()) if len(walls) else {}
    doors, ids = [], []
    for k, s in enumerate(fp.doors):
        st = _door(s, walls, tol, along, cfg) if k in measured else None
        crossings = _classify(s, st, walls, along, tol, stub) if st else []
        pieces = _split(st, crossings, (0.0, st.sup.rel.length), cfg, along) if st else []
        kept = [p for p in pieces if p.drop is None]
        if not kept:
            doors.append(s)
            ids.append(work.door_ids[k])
            continue
        u = st.sup.rel.u
        seg = {p: np.stack([s[0] + p.lo * u, s[0] + p.hi * u]) for p in pieces}
        at = [c.wall for c in crossings if c.tee and not c.stub]
        what = "a partition" if len(at) == 1 else "partitions"
        line = (f"split door {work.door_ids[k]} {_fmt(s[0])}-{_fmt(s[1])} at {work.wall_name(wi, np.array(at))} "
                f"({what} ending on its line inside the opening) into {len(kept)} "
                f"piece{'s' * (len(kept) != 1)}: "
                + ", ".join(f"{_fmt(seg[p][0])}-{_fmt(seg[p][1])} ({p.hi - p.lo:.3f} m)" for p in kept))
        changes.append(line + "".join(f"; dropped {_fmt(seg[p][0])}-{_fmt(seg[p][1])} ({p.hi - p.lo:.3f} m): {p.drop}"
                                      for p in pieces if p.drop is not None))
        doors += [seg[p] for p in kept]
        ids += [work.door_ids[k]] * len(kept)
    return work.with_doors(np.asarray(doors), ids)


def _snap_door_ends(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    fp = work.fp
    tol = touch_tol(fp, cfg)
    walls, wi = work.walls()
    doors = np.array(fp.doors)
    for i, s in work.doors():
        if len(walls) == 0:
            break
        sup = _support(s, walls, tol, cfg, door=True)
        if not sup.on_line.any() or sup.covered.any():
            continue  # off the line or over an opening: not an end to snap
        new = s.copy()
        for k in (0, 1):
            if not _within(sup.end_d[k], tol) and _within(sup.end_d[k], cfg.snap_m):
                new[k] = _snap_target(s, sup, k)
        if np.array_equal(new, s) or np.hypot(*(new[1] - new[0])) < G.MIN_SEGMENT_M \
                or float((new[1] - new[0]) @ sup.rel.u) <= 0:
            continue
        for k in (0, 1):
            if not np.array_equal(new[k], s[k]):
                changes.append(f"snapped door {work.door_ids[i]}'s end {_fmt(s[k])} to {_fmt(new[k])} "
                               f"({np.hypot(*(new[k] - s[k])):.3f} m, onto {work.wall_name(wi, sup.end_wall[k])})")
        doors[i] = new
    return work.with_doors(doors)


def _drop_doors_over_no_wall(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Doors that span no wall (no wall along them or near, an end touching none): an
    annotation over an open passage or in a room; the walls, and so the raster, stay as they are."""
    fp = work.fp
    walls, _ = work.walls()
    tol, along = touch_tol(fp, cfg), along_tol(fp, cfg)
    drop = set()
    for k, s in work.doors():
        if len(walls) == 0:
            break
        st = _door(s, walls, tol, along, cfg)
        if st.no_wall:
            drop.add(k)
            changes.append(f"dropped door {work.door_ids[k]} {_fmt(s[0])}-{_fmt(s[1])}: no wall runs along it "
                           f"(its ends are {st.sup.end_d[0]:.3f} m and {st.sup.end_d[1]:.3f} m from the nearest "
                           "wall), so it is no gap in any wall")
    keep = [k for k in range(len(fp.doors)) if k not in drop]
    return work.with_doors(fp.doors[keep], [work.door_ids[k] for k in keep])


def _drop_small_rooms(work: _Work, cfg: CheckConfig, changes: list[str]) -> _Work:
    """Rooms below ``min_room_area_m2`` leave the rooms (nobody stands in a closet, a shaft or
    a label box); their walls stay."""
    fp = work.fp
    if fp.room_labels and len(fp.room_labels) != len(fp.rooms):
        return work  # which label is whose is unclear: reported, not guessed
    _, small, _ = _room_problems(fp, cfg, np.array([fp.width_m, fp.height_m]))
    for i, area in small:
        changes.append(f"dropped {_room_name(fp, i)} from the rooms: {area:.2f} m² of floor, below the "
                       f"{cfg.min_room_area_m2:g} m² minimum (a closet, shaft or label box; its walls stay; "
                       "--keep-small-rooms keeps it)")
    gone = {i for i, _ in small}
    keep = [i for i in range(len(fp.rooms)) if i not in gone]
    labels = tuple(fp.room_labels[i] for i in keep) if fp.room_labels else ()
    return dataclasses.replace(work, fp=dataclasses.replace(fp, rooms=tuple(fp.rooms[i] for i in keep),
                                                            room_labels=labels))


def repair(fp: Plan, cfg: CheckConfig = CheckConfig()) -> tuple[Plan, list[str]]:
    """The plan with the safe repairs applied (module docstring) and a line per change."""
    changes: list[str] = []
    work = _drop_zero_length(fp, changes)
    work = _merge_split_doors(work, cfg, changes)
    work = _move_doors_onto_line(work, cfg, changes)
    work = _drop_stubs(work, cfg, changes)
    work = _trim_door_ends(work, cfg, changes)
    work = _split_doors_at_partitions(work, cfg, changes)
    work = _snap_door_ends(work, cfg, changes)
    work = _drop_doors_over_no_wall(work, cfg, changes)
    if not cfg.keep_small_rooms:
        work = _drop_small_rooms(work, cfg, changes)
    out, cut = G.cut_door_gaps(work.fp, touch_tol(work.fp, cfg), on_covered="remove", parallel_deg=cfg.parallel_deg,
                               door_ids=work.door_ids, wall_ids=work.wall_ids)
    return out, changes + cut


def rounded(fp: Plan) -> Plan:
    """``fp`` as its JSON file will read back (coordinates rounded)."""
    return type(fp).from_dict(fp.to_dict(), validate=False)
