"""Procedural houses: rooms, corridors, doors, windows, furniture and materials.

A house is laid out on an integer grid (``HouseConfig.grid_m``, 0.1 m) of wall centre lines:
a rectangular block is split binary-space-partition style into rooms (optionally around a
corridor), some neighbours merge into L-shaped rooms, a corner may be cut off (L-shaped
footprint), and a share of houses are made of two copies of one block (rotated by 180 deg,
mirrored or repeated side by side) so that distinct poses see near-identical views: the
multimodal posterior the paper is about. Walls have a thickness; each room's polygon is its
interior face, the rasters draw one line per face (Structured3D style), and doors are gaps
closed across the wall at both jambs. Furniture boxes stand in rooms but are not on the
floorplan (like Structured3D "full").

All randomness comes from the ``numpy.random.Generator`` passed in, so a house is a pure
function of (seed, config).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from cf2loc_jax.floorplan.plan import Floorplan
from cf2loc_jax.floorplan.geometry import polygon_area
from cf2loc_jax.core.errors import InputError

Range = tuple[float, float]

ROOM_LABELS = ("living", "bedroom", "kitchen", "bathroom", "office", "dining", "storage")


@dataclasses.dataclass(frozen=True)
class HouseConfig:
    """Every tunable of the generator (lengths in metres). Defaults follow issue 2 §4."""

    min_rooms: int = 2
    max_rooms: int = 12
    room_side_m: Range = (2.0, 7.0)  # centre-line extent of a rectangular room
    room_area_m2: Range = (8.0, 20.0)
    aspect: Range = (1.0, 1.8)  # house block width / height
    corridor_prob: float = 0.4  # houses with >= 4 rooms
    corridor_width_m: Range = (1.1, 1.6)
    l_room_prob: float = 0.35
    cut_corner_prob: float = 0.3
    symmetric_share: float = 0.25
    symmetry_kinds: tuple[str, ...] = ("rot180", "mirror", "repeat")
    wall_thickness_m: Range = (0.1, 0.2)
    door_width_m: Range = (0.7, 1.0)
    door_height_m: Range = (2.0, 2.2)
    extra_door_prob: float = 0.2
    window_prob: float = 0.6  # per exterior wall piece long enough for one
    window_width_m: Range = (0.8, 2.0)
    window_sill_m: Range = (0.7, 1.0)
    window_top_m: Range = (1.9, 2.2)
    ceiling_m: Range = (2.5, 3.0)
    furniture_per_room: tuple[int, int] = (1, 4)
    max_furniture_share: float = 0.3  # of a room's area
    resolution: float = 0.02  # raster m/px (the S3D map)
    margin_m: float = 0.5
    grid_m: float = 0.1
    # layout "block": a rectangle cut into rooms (above); "apartment": a hall from the entrance
    # with the rooms of a home's programme on both sides (:func:`_apartment_layout`)
    layout: str = "block"
    living_m2: Range = (15.0, 35.0)
    bedroom_m2: Range = (9.0, 16.0)
    kitchen_m2: Range = (6.0, 12.0)
    bath_m2: Range = (3.5, 6.0)
    second_bath_from: int = 7  # rooms besides the hall from which a second bathroom replaces a bedroom
    apartment_m2: Range = (40.0, 120.0)  # the whole home, hall included
    side_depth_m: Range = (3.0, 5.5)  # depth of the rooms on each side of the hall
    closets: tuple[int, int] = (0, 3)  # closets per apartment (corner boxes of rooms, not rooms)
    closet_side_m: Range = (0.6, 1.3)
    closet_max_m2: float = 1.9
    entrance_prob: float = 0.0  # the hall's end has an entrance door (an opening to the outside)

    def check(self) -> "HouseConfig":
        """Raise :class:`InputError` for values the generator cannot honour."""
        if not (1 <= self.min_rooms <= self.max_rooms <= 40):
            raise InputError(f"need 1 <= min_rooms <= max_rooms <= 40, got {self.min_rooms}..{self.max_rooms}")
        if not 0 <= self.symmetric_share <= 1:
            raise InputError(f"symmetric_share must lie in [0, 1], got {self.symmetric_share}")
        bad = set(self.symmetry_kinds) - {"rot180", "mirror", "repeat"}
        if bad or not self.symmetry_kinds:
            raise InputError(f"unknown symmetry kinds {sorted(bad)} (choose from rot180, mirror, repeat)")
        lo, hi = self.furniture_per_room
        if not 0 <= lo <= hi:
            raise InputError(f"furniture_per_room must be 0 <= lo <= hi, got {lo}..{hi}")
        if not (self.resolution > 0 and self.grid_m >= self.resolution):
            raise InputError("resolution must be > 0 and no larger than grid_m")
        if self.layout not in LAYOUTS:
            raise InputError(f"unknown layout {self.layout!r} (choose from {', '.join(LAYOUTS)})")
        if self.layout == "apartment" and self.min_rooms < 4:
            raise InputError(f"an apartment needs min_rooms >= 4 (the hall, a living room, kitchen and bath), "
                             f"got {self.min_rooms}")
        return self


LAYOUTS = ("block", "apartment")
ENTRANCE_TRIES = 4  # door widths drawn per outside stretch of the hall before the next one


PRESETS: dict[str, HouseConfig] = {
    "default": HouseConfig(),
    # Quick datasets for CPU training: small houses, light furniture, same appearance model.
    "small": HouseConfig(min_rooms=2, max_rooms=4, corridor_prob=0.0, cut_corner_prob=0.2,
                         furniture_per_room=(0, 2), room_area_m2=(8.0, 16.0)),
    # Homes as users bring them (issue 29): a hall from the entrance, 4-10 rooms of realistic
    # sizes on both sides of it, closets in room corners, 40-120 m2, no symmetric twins.
    "apartment": HouseConfig(layout="apartment", min_rooms=5, max_rooms=10, symmetric_share=0.0,
                             corridor_width_m=(1.3, 1.9), extra_door_prob=0.15, entrance_prob=1.0,
                             furniture_per_room=(0, 2)),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Appearance:
    """Materials and light. Material rows (see ``MATERIAL_COLUMNS``) hold an RGB colour in [0, 1]
    and the parameters of a procedural texture in surface coordinates (metres)."""

    wall: np.ndarray  # [R, M] per room
    floor: np.ndarray  # [R, M] per room
    ceiling: np.ndarray  # [3]
    frame: np.ndarray  # [3] door frames
    baseboard: np.ndarray  # [3]
    furniture: np.ndarray  # [F, 3]
    light: np.ndarray  # [R] per-room brightness factor
    light_azimuth: float  # direction of the key light (rad, map frame)

    def to_dict(self) -> dict:
        return {k: (np.round(v, 5).tolist() if isinstance(v, np.ndarray) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Appearance":
        f = {f.name: f for f in dataclasses.fields(cls)}
        return cls(**{k: (np.asarray(d[k], dtype=np.float64) if k != "light_azimuth" else float(d[k])) for k in f})


# Texture model: factor = 1 + a_u*sq(u/p_u) + a_v*sq(v/p_v) - a_g*grout(u, v; p_g) + a_h*hash(cell)
# + a_w*[v < h_w]; u, v are metres along the surface (walls: along the wall, height; floors: x, y).
MATERIAL_COLUMNS = ("r", "g", "b", "a_u", "p_u", "a_v", "p_v", "a_g", "p_g", "a_h", "a_w", "h_w")


@dataclasses.dataclass(frozen=True, eq=False)
class House:
    """A floorplan plus what the camera sees but the floorplan does not show."""

    floorplan: Floorplan
    furniture: np.ndarray  # [F, 4, 2] footprint corners, metres
    furniture_height: np.ndarray  # [F] metres
    appearance: Appearance
    ceiling_height: float
    door_height: float
    window_sill: float
    window_top: float
    symmetry: dict = dataclasses.field(default_factory=lambda: {"kind": "none"})

    def symmetric_pose(self, pose_px: np.ndarray) -> np.ndarray:
        """The pose that sees (near) the same view in a symmetric house: ``[..., 3]`` pixels.

        For ``mirror`` the view is the left-right mirror image (depth columns reversed).
        """
        kind = self.symmetry.get("kind", "none")
        p = np.array(pose_px, dtype=np.float64)
        res = self.floorplan.resolution
        if kind == "rot180":
            cx, cy = (v / res for v in self.symmetry["center_m"])
            return np.stack([2 * cx - p[..., 0], 2 * cy - p[..., 1], np.mod(p[..., 2] + math.pi, 2 * math.pi)], -1)
        if kind == "mirror":
            ax = self.symmetry["axis_x_m"] / res
            return np.stack([2 * ax - p[..., 0], p[..., 1], np.mod(math.pi - p[..., 2], 2 * math.pi)], -1)
        if kind == "repeat":  # the block left of the seam is repeated right of it
            dx = self.symmetry["shift_m"][0] / res
            dx = np.where(p[..., 0] < self.symmetry["seam_x_m"] / res, dx, -dx)
            return np.stack([p[..., 0] + dx, p[..., 1], p[..., 2]], -1)
        raise ValueError("this house has no symmetry")

    def to_dict(self) -> dict:
        return {
            "floorplan": self.floorplan.to_dict(),
            "furniture": [{"footprint": np.round(f, 5).tolist(), "height": round(float(h), 5)}
                          for f, h in zip(self.furniture, self.furniture_height)],
            "appearance": self.appearance.to_dict(),
            "ceiling_height": self.ceiling_height,
            "door_height": self.door_height,
            "window_sill": self.window_sill,
            "window_top": self.window_top,
            "symmetry": self.symmetry,
        }

    @classmethod
    def from_dict(cls, d: dict, path: str | None = None) -> "House":
        fp = Floorplan.from_dict(d["floorplan"], path)
        furn = d.get("furniture", [])
        return cls(
            floorplan=fp,
            furniture=np.asarray([f["footprint"] for f in furn], dtype=np.float64).reshape(-1, 4, 2),
            furniture_height=np.asarray([f["height"] for f in furn], dtype=np.float64),
            appearance=Appearance.from_dict(d["appearance"]),
            ceiling_height=float(d["ceiling_height"]),
            door_height=float(d["door_height"]),
            window_sill=float(d["window_sill"]),
            window_top=float(d["window_top"]),
            symmetry=dict(d.get("symmetry", {"kind": "none"})),
        )


# --------------------------------------------------------------------------- layout on the grid


@dataclasses.dataclass
class _Layout:
    """Rectangles ``[M, 4]`` (x0, y0, x1, y1) in grid units, the room of each, corridor rooms."""

    rects: np.ndarray
    room: np.ndarray
    corridors: set
    width: int
    height: int
    labels: dict = dataclasses.field(default_factory=dict)  # room id -> label (else drawn at random)


def _split_rects(rng, rects: list, k: int, smin: int, smax: int) -> list:
    """Binary-space-partition ``rects`` until there are ``k`` and none is longer than ``smax``."""
    rects = [tuple(r) for r in rects]
    while True:
        sides = [(r[2] - r[0], r[3] - r[1]) for r in rects]
        splittable = [i for i, (w, h) in enumerate(sides) if max(w, h) >= 2 * smin]
        too_long = [i for i in splittable if max(sides[i]) > smax]
        pool = too_long if len(rects) >= k else splittable
        if not pool:
            return rects
        area = np.array([sides[i][0] * sides[i][1] for i in pool], dtype=np.float64)
        i = pool[int(rng.choice(len(pool), p=area**2 / np.sum(area**2)))]
        x0, y0, x1, y1 = rects[i]
        w, h = sides[i]
        vertical = w > h or (w == h and rng.random() < 0.5)
        length = w if vertical else h
        cut = int(np.clip(round(length * rng.uniform(0.35, 0.65)), smin, length - smin))
        if vertical:
            parts = [(x0, y0, x0 + cut, y1), (x0 + cut, y0, x1, y1)]
        else:
            parts = [(x0, y0, x1, y0 + cut), (x0, y0 + cut, x1, y1)]
        rects[i:i + 1] = parts


def _shared_pieces(a: Sequence[int], b: Sequence[int]) -> tuple[int, int, int, int] | None:
    """The boundary two grid rectangles share: (axis, line, lo, hi) or ``None``.

    axis 0: a vertical line ``x = line`` spanning ``y in [lo, hi]``; axis 1: horizontal.
    """
    for axis, (lo_i, hi_i) in ((0, (0, 2)), (1, (1, 3))):
        o = 1 - axis
        if a[hi_i] == b[lo_i] or a[lo_i] == b[hi_i]:
            line = a[hi_i] if a[hi_i] == b[lo_i] else a[lo_i]
            lo, hi = max(a[o], b[o]), min(a[o + 2], b[o + 2])
            if hi > lo:
                return axis, line, lo, hi
    return None


def _room_graph(layout: _Layout, min_len: int) -> dict:
    """{(room_a, room_b): [(axis, line, lo, hi), ...]} for rooms sharing >= min_len of wall."""
    graph: dict = {}
    r = layout.rects
    for i in range(len(r)):
        for j in range(i + 1, len(r)):
            a, b = layout.room[i], layout.room[j]
            if a == b:
                continue
            piece = _shared_pieces(r[i], r[j])
            if piece is not None and piece[3] - piece[2] >= min_len:
                graph.setdefault((min(a, b), max(a, b)), []).append(piece)
    return graph


def _connected(rooms: Sequence[int], edges: Sequence[tuple[int, int]]) -> bool:
    rooms = list(rooms)
    parent = {x: x for x in rooms}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        if a in parent and b in parent:
            parent[find(a)] = find(b)
    return len({find(x) for x in rooms}) <= 1


def _block_layout(rng, n_rooms: int, cfg: HouseConfig, center_corridor: bool, door_min: int) -> _Layout:
    g = cfg.grid_m
    smin = int(math.ceil(cfg.room_side_m[0] / g))
    smax = int(math.floor(cfg.room_side_m[1] / g))
    corridor = n_rooms >= 4 and rng.random() < cfg.corridor_prob
    n_plain = n_rooms - int(corridor)
    merges = int(n_plain >= 3 and rng.random() < cfg.l_room_prob) + int(n_plain >= 7 and rng.random() < cfg.l_room_prob)
    cut = int(n_plain - merges >= 3 and rng.random() < cfg.cut_corner_prob)
    n_regions = n_plain + merges + cut
    area = sum(rng.uniform(*cfg.room_area_m2) for _ in range(n_regions)) / g**2
    aspect = rng.uniform(*cfg.aspect)
    width = max(smin, int(round(math.sqrt(area * aspect))))
    height = max(smin, int(round(area / width)))
    rects: list = []
    corridors: set = set()
    if corridor:
        cw = int(round(rng.uniform(*cfg.corridor_width_m) / g))
        height = max(height, 2 * smin + cw)
        if center_corridor:
            cw += (height - cw) % 2
            yc = (height - cw) // 2
        else:
            yc = int(rng.integers(smin, height - smin - cw + 1))
        top, bot = (0, 0, width, yc), (0, yc + cw, width, height)
        k_top = int(np.clip(round(n_regions * yc / (height - cw)), 1, n_regions - 1))
        rects = _split_rects(rng, [top], k_top, smin, smax) + _split_rects(rng, [bot], n_regions - k_top, smin, smax)
        rects.append((0, yc, width, yc + cw))
    else:
        rects = _split_rects(rng, [(0, 0, width, height)], n_regions, smin, smax)
    room = np.arange(len(rects))
    if corridor:
        corridors.add(len(rects) - 1)
    layout = _Layout(np.array(rects, dtype=np.int64), room, corridors, width, height)
    for _ in range(merges):
        _merge_l_room(rng, layout, smax)
    if cut:
        _cut_corner(rng, layout, door_min)
    ids, layout.room = np.unique(layout.room, return_inverse=True)
    layout.corridors = {int(np.searchsorted(ids, c)) for c in corridors}
    return layout


def _merge_l_room(rng, layout: _Layout, smax: int) -> None:
    """Merge two neighbouring rectangles into an L: they share the full side of exactly one."""
    r = layout.rects
    single = [i for i in range(len(r)) if np.sum(layout.room == layout.room[i]) == 1
              and layout.room[i] not in layout.corridors]
    pairs = []
    for i in single:
        for j in single:
            if i < j:
                piece = _shared_pieces(r[i], r[j])
                if piece is None:
                    continue
                axis, _, lo, hi = piece
                o = 1 - axis
                full_i = (r[i][o], r[i][o + 2]) == (lo, hi)
                full_j = (r[j][o], r[j][o + 2]) == (lo, hi)
                box = np.concatenate([np.minimum(r[i][:2], r[j][:2]), np.maximum(r[i][2:], r[j][2:])])
                if full_i != full_j and max(box[2] - box[0], box[3] - box[1]) <= smax * 1.2:
                    pairs.append((i, j))
    if pairs:
        i, j = pairs[int(rng.integers(len(pairs)))]
        layout.room[layout.room == layout.room[j]] = layout.room[i]


def _cut_corner(rng, layout: _Layout, door_min: int) -> None:
    """Drop one single-rectangle room at a block corner when the rest stays connected."""
    r = layout.rects
    cands = []
    for i in range(len(r)):
        if np.sum(layout.room == layout.room[i]) != 1 or layout.room[i] in layout.corridors:
            continue
        if (r[i][0] == 0 or r[i][2] == layout.width) and (r[i][1] == 0 or r[i][3] == layout.height):
            cands.append(i)
    for i in rng.permutation(cands):
        keep = np.arange(len(r)) != i
        trial = _Layout(r[keep], layout.room[keep], layout.corridors, layout.width, layout.height)
        if _connected(np.unique(trial.room), list(_room_graph(trial, door_min))):
            layout.rects, layout.room = trial.rects, trial.room
            return


def _programme(rng, k: int, cfg: HouseConfig) -> list[tuple[str, float]]:
    """The ``k`` rooms besides the hall, ``(label, area m2)``: a living room, a kitchen, one
    bathroom (two from ``second_bath_from`` rooms), bedrooms for the rest."""
    baths = 1 + int(k >= cfg.second_bath_from)
    kinds = ["living", "kitchen"] + ["bathroom"] * baths + ["bedroom"] * max(0, k - 2 - baths)
    ranges = {"living": cfg.living_m2, "kitchen": cfg.kitchen_m2, "bathroom": cfg.bath_m2, "bedroom": cfg.bedroom_m2}
    return [(kind, float(rng.uniform(*ranges[kind]))) for kind in kinds[:k]]


def _side_slots(rooms: list[tuple[int, float]], length: float, min_w: float) -> list[list[tuple[int, float]]] | None:
    """Rooms ``(id, area)`` of one side of the hall as slots along it: a slot narrower than
    ``min_w`` at the side's share of ``length`` takes the next smallest room behind it (the
    two stacked across the side's depth); ``None`` when no arrangement fits."""
    slots = [[r] for r in sorted(rooms, key=lambda r: r[1])]
    total = sum(a for _, a in rooms)
    while len(slots) > 1:
        widths = [length * sum(a for _, a in sl) / total for sl in slots]
        narrow = [i for i, (w, sl) in enumerate(zip(widths, slots)) if w < min_w and len(sl) == 1]
        if not narrow:
            break
        i = narrow[0]
        j = min((j for j in range(len(slots)) if j != i and len(slots[j]) == 1), key=lambda j: widths[j], default=None)
        if j is None:
            return None
        slots[i] = slots[i] + slots.pop(j)
    widths = [length * sum(a for _, a in sl) / total for sl in slots]
    return slots if min(widths) >= min_w * 0.999 else None


def _apartment_layout(rng, n_rooms: int, cfg: HouseConfig) -> _Layout | None:
    """A hall (the corridor) along the block with the programme's rooms on both sides, the
    sides' rooms in slots of widths proportional to their areas (two small ones stacked in a
    slot), closets carved out of room corners away from the hall. ``None``: draw again."""
    g = cfg.grid_m
    rooms = _programme(rng, n_rooms - 1, cfg)
    hall_w = rng.uniform(*cfg.corridor_width_m)
    sides: list[list[tuple[int, float]]] = [[], []]
    for rid, (_, area) in sorted(enumerate(rooms), key=lambda r: -r[1][1]):  # largest first, to the emptier side
        load = [sum(a for _, a in sd) for sd in sides]
        sides[int(load[1] < load[0]) if load[0] != load[1] else int(rng.integers(2))].append((rid, area))
    if not sides[1]:
        sides = [sides[0][1:], sides[0][:1]]
    depth = [rng.uniform(*cfg.side_depth_m) for _ in sides]
    length = float(np.mean([sum(a for _, a in sd) / d for sd, d in zip(sides, depth)]))
    depth = [sum(a for _, a in sd) / length for sd in sides]  # both sides as long as the hall
    total = length * (sum(depth) + hall_w)
    if not (cfg.apartment_m2[0] <= total <= cfg.apartment_m2[1]) or not all(
            cfg.side_depth_m[0] * 0.8 <= d <= cfg.side_depth_m[1] * 1.25 for d in depth):
        return None
    L = int(round(length / g))
    d_grid = [int(round(d / g)) for d in depth]
    hw = int(round(hall_w / g))
    smin = int(math.ceil(cfg.room_side_m[0] / g))
    rects, owner = [], []
    for side, (sd, d) in enumerate(zip(sides, d_grid)):
        slots = _side_slots(sd, L, smin)
        if slots is None:
            return None
        slots = [slots[i] for i in rng.permutation(len(slots))]
        area = sum(a for _, a in sd)
        y_hall, y_far = (d, 0) if side == 0 else (d_grid[0] + hw, d_grid[0] + hw + d)
        x = 0
        for k, slot in enumerate(slots):
            x1 = L if k == len(slots) - 1 else x + int(round(L * sum(a for _, a in slot) / area))
            if len(slot) == 1:
                parts = [(slot[0][0], y_hall, y_far)]
            else:  # the larger room by the hall, the smaller one behind it
                (big, ab), (small, a_s) = sorted(slot, key=lambda r: -r[1])
                y_mid = y_hall + int(round((y_far - y_hall) * ab / (ab + a_s)))
                parts = [(big, y_hall, y_mid), (small, y_mid, y_far)]
            for rid, ya, yb in parts:
                if abs(yb - ya) < smin * 0.6:
                    return None
                rects.append((x, min(ya, yb), x1, max(ya, yb)))
                owner.append(rid)
            x = x1
    hall = len(rooms)
    rects.append((0, d_grid[0], L, d_grid[0] + hw))
    owner.append(hall)
    layout = _Layout(np.array(rects, dtype=np.int64), np.array(owner), {hall}, L, d_grid[0] + hw + d_grid[1],
                     labels={**{i: lab for i, (lab, _) in enumerate(rooms)}, hall: "corridor"})
    for _ in range(int(rng.integers(cfg.closets[0], cfg.closets[1] + 1))):
        _carve_closet(rng, layout, cfg)
    return layout


def _carve_closet(rng, layout: _Layout, cfg: HouseConfig) -> None:
    """A closet (not a room) in a corner of a one-rectangle room, on the side away from the
    hall: the room becomes an L around it (two rectangles of the same room)."""
    g = cfg.grid_m
    single = [i for i in range(len(layout.rects)) if layout.room[i] not in layout.corridors
              and np.sum(layout.room == layout.room[i]) == 1 and layout.labels.get(int(layout.room[i])) != "bathroom"]
    if not single:
        return
    i = single[int(rng.integers(len(single)))]
    x0, y0, x1, y1 = (int(v) for v in layout.rects[i])
    hall = layout.rects[next(iter(layout.corridors)) == layout.room][0]
    far_top = y1 <= hall[1]  # rooms above the hall have their far side at y0
    for _ in range(10):
        bw, bd = (int(round(rng.uniform(*cfg.closet_side_m) / g)) for _ in range(2))
        if bw * bd * g * g <= cfg.closet_max_m2:
            break
    else:
        return
    smin = int(math.ceil(cfg.room_side_m[0] / g))
    if x1 - x0 - bw < smin or y1 - y0 - bd < smin:
        return
    left = bool(rng.random() < 0.5)
    bx0, bx1 = (x0, x0 + bw) if left else (x1 - bw, x1)
    by0, by1 = (y0, y0 + bd) if far_top else (y1 - bd, y1)
    beside = (bx1, by0, x1, by1) if left else (x0, by0, bx0, by1)  # the strip beside the closet
    rest = (x0, by1, x1, y1) if far_top else (x0, y0, x1, by0)
    rid = layout.room[i]
    keep = np.arange(len(layout.rects)) != i
    layout.rects = np.concatenate([layout.rects[keep], np.array([beside, rest], dtype=np.int64)])
    layout.room = np.concatenate([layout.room[keep], [rid, rid]])


def _transform_rects(rects: np.ndarray, kind: str, w: int, h: int) -> np.ndarray:
    x0, y0, x1, y1 = rects.T
    if kind == "rot180":
        return np.stack([2 * w - x1, h - y1, 2 * w - x0, h - y0], 1)
    if kind == "mirror":
        return np.stack([2 * w - x1, y0, 2 * w - x0, y1], 1)
    return np.stack([x0 + w, y0, x1 + w, y1], 1)  # repeat


def _transform_points(pts: np.ndarray, kind: str, w: float, h: float) -> np.ndarray:
    """Grid-unit (or metre, with ``w``, ``h`` in the same unit) point map of a symmetry."""
    pts = np.array(pts, dtype=np.float64)
    x, y = pts[..., 0], pts[..., 1]
    if kind == "rot180":
        return np.stack([2 * w - x, h - y], -1)
    if kind == "mirror":
        return np.stack([2 * w - x, y], -1)
    return np.stack([x + w, y], -1)


# --------------------------------------------------------------------------- polygons


def rect_union_outline(rects: np.ndarray) -> np.ndarray | None:
    """Outline ``[K, 2]`` of a union of axis-aligned rectangles, clockwise on screen (y down);
    ``None`` unless the union is one simple polygon."""
    xs = np.unique(rects[:, [0, 2]])
    ys = np.unique(rects[:, [1, 3]])
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    cov = np.zeros((len(cy) + 2, len(cx) + 2), dtype=bool)
    for x0, y0, x1, y1 in rects:
        cov[1:-1, 1:-1] |= (cy[:, None] > y0) & (cy[:, None] < y1) & (cx[None, :] > x0) & (cx[None, :] < x1)
    nxt: dict = {}
    for i, j in zip(*np.nonzero(cov[1:-1, 1:-1])):
        ci, cj = i + 1, j + 1
        sides = (
            (not cov[ci - 1, cj], (j, i), (j + 1, i)),  # top, left -> right
            (not cov[ci, cj + 1], (j + 1, i), (j + 1, i + 1)),  # right, downwards
            (not cov[ci + 1, cj], (j + 1, i + 1), (j, i + 1)),  # bottom, right -> left
            (not cov[ci, cj - 1], (j, i + 1), (j, i)),  # left, upwards
        )
        for open_, a, b in sides:
            if open_:
                if a in nxt:
                    return None  # two loops touch at a vertex
                nxt[a] = b
    if not nxt:
        return None
    start = next(iter(nxt))
    loop, cur = [start], nxt[start]
    while cur != start:
        loop.append(cur)
        cur = nxt[cur]
        if len(loop) > len(nxt):
            return None
    if len(loop) != len(nxt):
        return None  # several loops (holes or pieces)
    pts = np.array([(xs[a], ys[b]) for a, b in loop], dtype=np.float64)
    # Drop vertices in the middle of straight runs.
    prev, nxt_pts = np.roll(pts, 1, 0), np.roll(pts, -1, 0)
    turn = (pts[:, 0] - prev[:, 0]) * (nxt_pts[:, 1] - pts[:, 1]) - (pts[:, 1] - prev[:, 1]) * (nxt_pts[:, 0] - pts[:, 0])
    return pts[turn != 0]


def inset_rectilinear(poly: np.ndarray, d: float) -> np.ndarray:
    """Move every edge of a clockwise-on-screen rectilinear polygon inwards by ``d``."""
    e_next = np.roll(poly, -1, 0) - poly
    e_prev = poly - np.roll(poly, 1, 0)
    n = lambda e: np.stack([-e[:, 1], e[:, 0]], 1) / np.linalg.norm(e, axis=1, keepdims=True)  # noqa: E731
    return poly + d * (n(e_next) + n(e_prev))


def point_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of points ``[N, 2]`` against ``poly`` ``[K, 2]`` (boundary: either way)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    a, b = poly, np.roll(poly, -1, 0)
    y = pts[:, 1:2]
    crosses = (a[None, :, 1] <= y) != (b[None, :, 1] <= y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    return (np.sum(crosses & (x > pts[:, 0:1]), axis=1) % 2) == 1


# --------------------------------------------------------------------------- openings


def _snap_px(v: float, res: float) -> float:
    """Nearest pixel centre ((k + 0.5) * res), so jambs are centred on their 1-px lines."""
    return (math.floor(v / res) + 0.5) * res


def _door_on(rng, piece, cfg: HouseConfig, t: float, to_m) -> np.ndarray | None:
    axis, line, lo, hi = piece
    g, res = cfg.grid_m, cfg.resolution
    clear = t / 2 + 0.15
    span = (hi - lo) * g
    w = round(rng.uniform(*cfg.door_width_m) / res) * res
    if span < w + 2 * clear:
        return None
    s0 = _snap_px(lo * g + clear + rng.uniform(0, span - w - 2 * clear), res)
    seg = np.array([[line * g, s0], [line * g, s0 + w]]) if axis == 0 else np.array([[s0, line * g], [s0 + w, line * g]])
    return to_m(seg)


def _exterior_pieces(layout: _Layout) -> list[tuple[int, int, int, int, int]]:
    """(rect, axis, line, lo, hi) stretches of rectangle sides on the house's outside."""
    r = layout.rects
    out = []
    for i, (x0, y0, x1, y1) in enumerate(r):
        for axis, line, lo, hi, side in ((0, x0, y0, y1, -1), (0, x1, y0, y1, 1), (1, y0, x0, x1, -1), (1, y1, x0, x1, 1)):
            covered = []
            for j, q in enumerate(r):
                if j == i:
                    continue
                if axis == 0 and (q[2] == line if side < 0 else q[0] == line):
                    covered.append((max(lo, q[1]), min(hi, q[3])))
                if axis == 1 and (q[3] == line if side < 0 else q[1] == line):
                    covered.append((max(lo, q[0]), min(hi, q[2])))
            pos = lo
            for a, b in sorted(c for c in covered if c[1] > c[0]):
                if a > pos:
                    out.append((i, axis, line, pos, a))
                pos = max(pos, b)
            if hi > pos:
                out.append((i, axis, line, pos, hi))
    return out


def _entrance(rng, layout: _Layout, pieces, cfg: HouseConfig, t: float):
    """``(piece, door segment)`` of an entrance on an outside stretch of the hall, an end of
    it first (a hall from the entrance); ``None`` where no door fits."""
    hall = [p for p in pieces if layout.room[p[0]] in layout.corridors]
    ends = [p for p in hall if p[1] == 0]
    for piece in ends + [p for p in hall if p[1] != 0]:
        for _ in range(ENTRANCE_TRIES):  # door widths are drawn: a narrower one may fit
            seg = _door_on(rng, piece[1:], cfg, t, lambda s: s)
            if seg is not None:
                return piece, seg
    return None


def _windows_on(rng, pieces, cfg: HouseConfig, t: float, to_m) -> list[np.ndarray]:
    g = cfg.grid_m
    out = []
    for _, axis, line, lo, hi in pieces:
        clear = t / 2 + 0.3
        span = (hi - lo) * g
        if span < cfg.window_width_m[0] + 2 * clear or rng.random() >= cfg.window_prob:
            continue
        w = min(rng.uniform(*cfg.window_width_m), span - 2 * clear)
        s0 = lo * g + clear + rng.uniform(0, span - w - 2 * clear)
        seg = np.array([[line * g, s0], [line * g, s0 + w]]) if axis == 0 else np.array([[s0, line * g], [s0 + w, line * g]])
        out.append(to_m(seg))
    return out


# --------------------------------------------------------------------------- furniture and looks

# (name, width range along the wall, depth range, height range, against a wall)
FURNITURE = (
    ("bed", (1.4, 2.0), (1.9, 2.1), (0.45, 0.6), True),
    ("sofa", (1.6, 2.4), (0.8, 1.0), (0.75, 0.95), True),
    ("wardrobe", (1.0, 2.0), (0.55, 0.65), (1.9, 2.2), True),
    ("shelf", (0.8, 1.4), (0.3, 0.4), (1.2, 2.0), True),
    ("cabinet", (0.6, 1.2), (0.4, 0.6), (0.8, 1.0), True),
    ("table", (0.8, 1.6), (0.7, 1.0), (0.72, 0.78), False),
)


def _place_furniture(rng, poly: np.ndarray, doors: np.ndarray, placed: list, cfg: HouseConfig, k: int):
    """Up to ``k`` axis-aligned boxes inside ``poly`` that keep doorways clear."""
    out = []
    budget = cfg.max_furniture_share * abs(polygon_area(poly))
    edges = np.stack([poly, np.roll(poly, -1, 0)], 1)
    lo, hi = poly.min(0), poly.max(0)
    door_mid = doors.mean(axis=1) if len(doors) else np.zeros((0, 2))
    for _ in range(k):
        for _try in range(12):
            name, wr, dr, hr, wall = FURNITURE[int(rng.integers(len(FURNITURE)))]
            w, d, h = rng.uniform(*wr), rng.uniform(*dr), rng.uniform(*hr)
            if wall:
                e = edges[int(rng.integers(len(edges)))]
                direction = e[1] - e[0]
                length = float(np.hypot(*direction))
                if length < w + 0.2:
                    continue
                direction /= length
                inward = np.array([-direction[1], direction[0]])
                s = rng.uniform(0.1, length - w - 0.1)
                p0 = e[0] + direction * s + inward * 0.02
                box = np.stack([p0, p0 + direction * w, p0 + direction * w + inward * d, p0 + inward * d])
            else:
                if np.any(hi - lo < np.array([w, d]) + 1.6):
                    continue
                c = rng.uniform(lo + 0.8 + np.array([w, d]) / 2, hi - 0.8 - np.array([w, d]) / 2)
                hw = np.array([w, d]) / 2
                box = np.array([c - hw, [c[0] + hw[0], c[1] - hw[1]], c + hw, [c[0] - hw[0], c[1] + hw[1]]])
            bmin, bmax = box.min(0), box.max(0)
            if not np.all(point_in_polygon(box, poly)):
                continue
            inside = (poly[:, 0] > bmin[0] + 1e-6) & (poly[:, 0] < bmax[0] - 1e-6) & \
                     (poly[:, 1] > bmin[1] + 1e-6) & (poly[:, 1] < bmax[1] - 1e-6)
            if inside.any():
                continue
            if len(door_mid) and np.min(_box_distance(door_mid, bmin, bmax)) < 1.0:
                continue
            if any(np.all(bmin < qmax + 0.15) and np.all(qmin - 0.15 < bmax) for qmin, qmax, _ in placed):
                continue
            if (bmax - bmin).prod() > budget:
                continue
            budget -= (bmax - bmin).prod()
            placed.append((bmin, bmax, h))
            out.append((box, h))
            break
    return out


def _box_distance(pts: np.ndarray, bmin: np.ndarray, bmax: np.ndarray) -> np.ndarray:
    d = np.maximum(np.maximum(bmin - pts, pts - bmax), 0.0)
    return np.hypot(d[:, 0], d[:, 1])


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - math.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _wall_material(rng) -> np.ndarray:
    rgb = _hsv(rng.random(), rng.uniform(0.03, 0.45), rng.uniform(0.55, 0.95))
    m = np.zeros(len(MATERIAL_COLUMNS))
    m[:3] = rgb
    m[[4, 6, 8]] = 1.0
    kind = rng.integers(4)
    if kind == 1:  # vertical stripes (wallpaper)
        m[3], m[4] = rng.uniform(0.04, 0.12), rng.uniform(0.15, 0.6)
    elif kind == 2:  # wainscot: a lower band of another shade
        m[10], m[11] = rng.uniform(-0.3, 0.25), rng.uniform(0.8, 1.1)
    elif kind == 3:  # tiles (bathroom-like)
        m[7], m[8] = rng.uniform(0.1, 0.25), rng.uniform(0.2, 0.4)
    return m


def _floor_material(rng) -> np.ndarray:
    m = np.zeros(len(MATERIAL_COLUMNS))
    m[[4, 6, 8]] = 1.0
    kind = rng.integers(3)
    if kind == 0:  # wooden planks
        m[:3] = _hsv(rng.uniform(0.05, 0.12), rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.75))
        along_x = rng.random() < 0.5
        m[4 if along_x else 6] = rng.uniform(0.12, 0.25)  # plank width (hash cells)
        m[6 if along_x else 4] = rng.uniform(1.0, 2.0)  # plank length
        m[9] = rng.uniform(0.1, 0.25)
    elif kind == 1:  # tiles with grout lines
        m[:3] = _hsv(rng.random(), rng.uniform(0.0, 0.3), rng.uniform(0.45, 0.9))
        m[7], m[8] = rng.uniform(0.15, 0.35), rng.uniform(0.3, 0.8)
    else:  # carpet / plain with a checker of two shades
        m[:3] = _hsv(rng.random(), rng.uniform(0.05, 0.5), rng.uniform(0.3, 0.7))
        m[3], m[4] = rng.uniform(0.0, 0.06), rng.uniform(0.3, 0.6)
        m[5], m[6] = m[3], m[4]
    return m


def make_appearance(rng, n_rooms: int, n_furniture: int) -> Appearance:
    """Random materials and light for a house (used for user floorplans too)."""
    return Appearance(
        wall=np.stack([_wall_material(rng) for _ in range(n_rooms)]) if n_rooms else np.zeros((0, len(MATERIAL_COLUMNS))),
        floor=np.stack([_floor_material(rng) for _ in range(n_rooms)]) if n_rooms else np.zeros((0, len(MATERIAL_COLUMNS))),
        ceiling=_hsv(rng.random(), rng.uniform(0.0, 0.08), rng.uniform(0.85, 0.98)),
        frame=_hsv(rng.uniform(0.05, 0.12), rng.uniform(0.0, 0.6), rng.uniform(0.3, 0.95)),
        baseboard=_hsv(rng.random(), rng.uniform(0.0, 0.2), rng.uniform(0.2, 0.95)),
        furniture=np.stack([_hsv(rng.random(), rng.uniform(0.1, 0.7), rng.uniform(0.15, 0.85))
                            for _ in range(n_furniture)]) if n_furniture else np.zeros((0, 3)),
        light=rng.uniform(0.8, 1.15, size=n_rooms),
        light_azimuth=float(rng.uniform(0, 2 * math.pi)),
    )


def house_from_floorplan(fp: Floorplan, seed: int = 0, cfg: HouseConfig | None = None) -> House:
    """A renderable house for a user's floorplan: materials, heights and (when ``cfg`` is given)
    furniture drawn from ``seed``; without ``cfg`` no furniture and a 2.7 m ceiling."""
    rng = np.random.default_rng(seed)
    furniture, heights = [], []
    if cfg is not None:
        placed: list = []
        for poly in fp.rooms:
            for box, hgt in _place_furniture(rng, poly, fp.doors, placed, cfg,
                                             int(rng.integers(cfg.furniture_per_room[0], cfg.furniture_per_room[1] + 1))):
                furniture.append(box)
                heights.append(hgt)
    ceiling = float(rng.uniform(*cfg.ceiling_m)) if cfg is not None else 2.7
    return House(floorplan=fp, furniture=np.asarray(furniture, dtype=np.float64).reshape(-1, 4, 2),
                 furniture_height=np.asarray(heights, dtype=np.float64),
                 appearance=make_appearance(rng, len(fp.rooms), len(furniture)), ceiling_height=ceiling,
                 door_height=min(2.1, ceiling - 0.2), window_sill=0.9, window_top=min(2.1, ceiling - 0.3))


# --------------------------------------------------------------------------- the house


def generate_house(rng: np.random.Generator, cfg: HouseConfig = HouseConfig()) -> House:
    """One random house (see the module docstring)."""
    for _ in range(50):
        house = _try_house(rng, cfg)
        if house is not None:
            return house
    raise RuntimeError("could not lay out a house with this configuration (rooms too small for doors?)")


def _try_house(rng: np.random.Generator, cfg: HouseConfig) -> House | None:
    g, res = cfg.grid_m, cfg.resolution
    t = (2 * round((rng.uniform(*cfg.wall_thickness_m) / res - 1) / 2) + 1) * res  # odd multiple of res
    door_min = int(math.ceil((cfg.door_width_m[1] + 2 * (t / 2 + 0.15)) / g))
    n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
    kind = "none"
    if n >= 2 and rng.random() < cfg.symmetric_share:
        kind = str(cfg.symmetry_kinds[int(rng.integers(len(cfg.symmetry_kinds)))])
    if cfg.layout == "apartment":
        base = _apartment_layout(rng, n, cfg)
        if base is None:
            return None
    else:
        base = _block_layout(rng, max(1, n // 2) if kind != "none" else n, cfg, kind == "rot180", door_min)
    w, h = base.width, base.height
    origin = cfg.margin_m
    to_m = lambda pts: np.asarray(pts, dtype=np.float64) + origin  # noqa: E731  (grid metres -> raster frame)

    if kind == "none":
        layout = base
    else:
        copy_room = base.room + base.room.max() + 1
        for c in base.corridors:  # a corridor crossing the seam stays one room
            copy_room[base.room == c] = c
        layout = _Layout(np.concatenate([base.rects, _transform_rects(base.rects, kind, w, h)]),
                         np.concatenate([base.room, copy_room]), set(base.corridors), 2 * w, h)
    n_base_rects = len(base.rects)

    if len(np.unique(layout.room)) > max(cfg.max_rooms, 2 if kind != "none" else 1):
        return None  # extra splits for over-long rooms overshot the room budget
    # Doors: a random spanning tree over the base block (corridor first), plus extras.
    graph = _room_graph(layout, door_min)
    base_rooms = set(np.unique(base.room).tolist())
    doors: list[np.ndarray] = []
    parent = {r: r for r in np.unique(layout.room).tolist()}

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    def add_door(pair, mirror_too: bool):
        piece = graph[pair][int(rng.integers(len(graph[pair])))]
        seg = _door_on(rng, piece, cfg, t, lambda s: s)
        if seg is None:
            return False
        segs = [to_m(seg)]
        if mirror_too:
            segs.append(to_m(_transform_points(seg, kind, w * g, h * g)))
        if any(_doors_clash(s, d) for s in segs for d in doors):
            return False
        doors.extend(segs)
        return True

    def union(pair):
        parent[find(pair[0])] = find(pair[1])

    in_base = [p for p in graph if p[0] in base_rooms and p[1] in base_rooms]
    order = sorted(in_base, key=lambda p: (0 if (p[0] in layout.corridors or p[1] in layout.corridors) else 1, rng.random()))
    for pair in order:
        if find(pair[0]) != find(pair[1]) or rng.random() < cfg.extra_door_prob:
            if add_door(pair, kind != "none") and find(pair[0]) != find(pair[1]):
                union(pair)
                if kind != "none":
                    union(tuple(_copy_pair(pair, base, copy_room)))
    if kind != "none":
        seam = [p for p in graph if (p[0] in base_rooms) != (p[1] in base_rooms)]
        for pair in [seam[i] for i in rng.permutation(len(seam))]:
            if find(pair[0]) != find(pair[1]):
                if _seam_door(rng, graph[pair], kind, cfg, t, w, h, doors, to_m):
                    union(pair)
    if len({find(r) for r in parent}) != 1:
        return None  # a layout without room for connecting doors: draw again

    # Windows on the outside, generated on the base and copied in symmetric houses.
    ext = _exterior_pieces(layout)
    ext_base = [p for p in ext if p[0] < n_base_rects]
    if cfg.entrance_prob > 0 and rng.random() < cfg.entrance_prob:
        entrance = _entrance(rng, layout, ext_base, cfg, t)
        if entrance is None:
            return None  # no door fits the hall's outside: draw again
        doors.append(to_m(entrance[1]))
        ext_base = [p for p in ext_base if p != entrance[0]]
    windows = _windows_on(rng, ext_base, cfg, t, lambda s: s)
    if kind != "none":
        windows += [_transform_points(s, kind, w * g, h * g) for s in windows]
        windows = [s for s in windows if _on_exterior(s, ext, g)]
    windows = [to_m(s) for s in windows]

    # Room polygons: the outline of each room's rectangles, moved in by half a wall.
    room_ids = np.unique(layout.room)
    polys, labels = [], []
    for rid in room_ids:
        outline = rect_union_outline(layout.rects[layout.room == rid] * g)
        if outline is None:
            return None
        polys.append(inset_rectilinear(to_m(outline), t / 2))
        label = layout.labels.get(int(rid))
        if label is None:
            label = "corridor" if rid in layout.corridors else ROOM_LABELS[int(rng.integers(len(ROOM_LABELS)))]
        labels.append(label)
    walls = np.concatenate([np.stack([p, np.roll(p, -1, 0)], 1) for p in polys])
    fp = Floorplan.fit(walls, polys, res, cfg.margin_m, doors=np.asarray(doors).reshape(-1, 2, 2),
                       windows=np.asarray(windows).reshape(-1, 2, 2), room_labels=tuple(labels),
                       wall_thickness=t).with_door_gaps()

    # Furniture (per base room; copied with the symmetry), then materials.
    lo_f, hi_f = cfg.furniture_per_room
    placed: list = []
    furniture, heights, owner = [], [], []
    base_ids = [int(r) for r in room_ids if r in base_rooms or kind == "none"]
    for rid in base_ids:
        if rid in layout.corridors:
            continue
        for box, hgt in _place_furniture(rng, polys[int(np.nonzero(room_ids == rid)[0][0])], fp.doors, placed,
                                         cfg, int(rng.integers(lo_f, hi_f + 1))):
            furniture.append(box)
            heights.append(hgt)
            owner.append(rid)
    app = make_appearance(rng, len(room_ids), len(furniture))
    if kind != "none":
        fur_copy = [to_m(_transform_points(b - origin, kind, w * g, h * g)) for b in furniture]
        furniture += fur_copy
        heights += heights
        app = _copy_looks(app, base, copy_room, room_ids)
    ceiling = float(rng.uniform(*cfg.ceiling_m))
    symmetry: dict[str, Any] = {"kind": kind}
    if kind == "rot180":
        symmetry["center_m"] = [origin + w * g, origin + h * g / 2]
    elif kind == "mirror":
        symmetry["axis_x_m"] = origin + w * g
    elif kind == "repeat":
        symmetry["shift_m"] = [w * g, 0.0]
        symmetry["seam_x_m"] = origin + w * g
    return House(
        floorplan=fp,
        furniture=np.asarray(furniture, dtype=np.float64).reshape(-1, 4, 2),
        furniture_height=np.asarray(heights, dtype=np.float64),
        appearance=app,
        ceiling_height=ceiling,
        door_height=float(min(rng.uniform(*cfg.door_height_m), ceiling - 0.2)),
        window_sill=float(rng.uniform(*cfg.window_sill_m)),
        window_top=float(min(rng.uniform(*cfg.window_top_m), ceiling - 0.2)),
        symmetry=symmetry,
    )


def _doors_clash(a: np.ndarray, b: np.ndarray, gap: float = 0.3) -> bool:
    """Whether two door segments lie on one wall line with less than ``gap`` between them."""
    axis = 0 if abs(a[0, 0] - a[1, 0]) < 1e-9 else 1  # 0: vertical door (constant x)
    if abs(b[0, axis] - b[1, axis]) > 1e-9 or abs(a[0, axis] - b[0, axis]) > 1e-6:
        return False
    o = 1 - axis
    (a0, a1), (b0, b1) = sorted(a[:, o]), sorted(b[:, o])
    return a0 < b1 + gap and b0 < a1 + gap


def _copy_pair(pair, base: _Layout, copy_room: np.ndarray) -> tuple[int, int]:
    m = {int(a): int(b) for a, b in zip(base.room, copy_room)}
    return m[pair[0]], m[pair[1]]


def _seam_door(rng, pieces, kind, cfg, t, w, h, doors, to_m) -> bool:
    """A door across the seam; for rot180 also its rotated twin (or one centred door)."""
    for piece in [pieces[i] for i in rng.permutation(len(pieces))]:
        seg = _door_on(rng, piece, cfg, t, lambda s: s)
        if seg is None:
            continue
        segs = [seg]
        if kind == "rot180":
            twin = _transform_points(seg, kind, w * cfg.grid_m, h * cfg.grid_m)
            lo, hi = sorted(seg[:, 1]), sorted(twin[:, 1])
            if hi[0] < lo[1] + 0.2 and lo[0] < hi[1] + 0.2:  # overlapping twins: centre one door
                mid = h * cfg.grid_m / 2
                y0 = _snap_px(mid - (lo[1] - lo[0]) / 2, cfg.resolution)
                seg = seg.copy()
                seg[:, 1] = [y0, 2 * mid - y0]  # exactly symmetric, both ends on pixel centres
                _, _, a, b = piece
                if not (a * cfg.grid_m + t / 2 + 0.1 <= y0 and 2 * mid - y0 <= b * cfg.grid_m - t / 2 - 0.1):
                    continue
                segs = [seg]
            else:
                segs.append(twin)
        doors.extend(to_m(s) for s in segs)
        return True
    return False


def _on_exterior(seg: np.ndarray, ext, g: float) -> bool:
    (x0, y0), (x1, y1) = seg
    for _, axis, line, lo, hi in ext:
        if axis == 0 and abs(x0 - line * g) < 1e-6 and abs(x1 - line * g) < 1e-6:
            if lo * g - 1e-6 <= min(y0, y1) and max(y0, y1) <= hi * g + 1e-6:
                return True
        if axis == 1 and abs(y0 - line * g) < 1e-6 and abs(y1 - line * g) < 1e-6:
            if lo * g - 1e-6 <= min(x0, x1) and max(x0, x1) <= hi * g + 1e-6:
                return True
    return False


def _copy_looks(app: Appearance, base: _Layout, copy_room: np.ndarray, room_ids: np.ndarray) -> Appearance:
    """Copies get their original's materials and light, so symmetric views really match."""
    idx = {int(r): i for i, r in enumerate(room_ids)}
    wall, floor, light = app.wall.copy(), app.floor.copy(), app.light.copy()
    for a, b in zip(base.room, copy_room):
        wall[idx[int(b)]] = wall[idx[int(a)]]
        floor[idx[int(b)]] = floor[idx[int(a)]]
        light[idx[int(b)]] = light[idx[int(a)]]
    return dataclasses.replace(app, wall=wall, floor=floor, light=light,
                               furniture=np.concatenate([app.furniture, app.furniture]))
