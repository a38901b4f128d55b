"""Camera walks through a house: routes between random goals, a frame every 0.2-0.5 m, odometry.

A walk is what a person carrying a phone (or a robot) records on the way through a flat:

1. **Free space.** The walkable raster is the rooms and the door passages between them
   (:func:`cf2loc_jax.floorplan.plan.room_free_space`: never the outside of a plan whose
   entrance is an opening in its outer wall); distance transforms give
   every map pixel's clearance to the walls and to the furniture. A coarse grid
   (``TrajectoryConfig.grid_m``) keeps the cells whose centre lies ``wall_clearance_m`` from the
   walls and ``furniture_clearance_m`` from the furniture; walks stay in its largest connected part.
2. **Route.** A* over the grid (8 neighbours, pure Python: a few thousand cells) from the current
   position to a random goal at least ``min_goal_m`` away. A move costs more where the clearance
   is below ``comfort_m``, so routes keep to the middle of rooms and doorways; Laplacian smoothing
   (a point moves only where it keeps the clearances) rounds the corners. At the goal a new leg
   starts towards the next goal.
3. **Frames.** Each step's length is drawn uniformly from ``step_m`` and the next frame is the
   first point of the route at exactly that straight-line distance. The heading is the route's
   direction ``HEADING_LOOKAHEAD_M`` ahead plus a smooth look-around term (``look_components``
   sinusoids of the distance walked). Every straight step between two frames keeps
   ``min_step_clearance_m`` from walls and furniture; a walk that would not is drawn again.
4. **Kidnapping.** A kidnapped walk jumps, at a frame drawn in ``kidnap_window`` (a share of the
   frames), to a random allowed pose in another room (a one-room house: at least
   ``KIDNAP_MIN_DISTANCE_M`` away in its room) and walks on from there. The odometry of
   that step is the normal step the walker would have taken (:attr:`Walk.believed`).
5. **Odometry** (:class:`OdometryNoise`): the relative pose of frame ``k + 1`` in frame ``k``'s
   local frame (:func:`cf2loc_jax.core.geometry.relative`) in metres, with independent Gaussian
   noise per step whose sigma grows with the motion, plus an optional constant bias.

Everything random comes from the generator passed in, so a walk is a pure function of (seed,
house, settings).
"""

from __future__ import annotations

import dataclasses
import heapq
import math

import cv2
import numpy as np

from cf2loc_jax.core import geometry
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.floorplan.geometry import polygon_mask, render_gray
from cf2loc_jax.floorplan.plan import room_free_space
from cf2loc_jax.synthetic.houses import House
from cf2loc_jax.synthetic.render import Camera, SceneGeometry, View, ViewConditions, ViewConfig, render_view

SPLITS = ("train", "val", "test")
HEADING_LOOKAHEAD_M = 0.2  # the heading looks at the route this far ahead
KIDNAP_MIN_DISTANCE_M = 2.0  # a one-room house: the jump lands at least this far away
SMOOTH_RATE = 0.5  # share of the way to its neighbours' mean a route point moves per iteration
MAX_LEGS = 64  # a walk needing more legs than this (goals too close together) is drawn again
MOVES = tuple((dr, dc, math.hypot(dr, dc)) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc)


@dataclasses.dataclass(frozen=True)
class OdometryNoise:
    """Per-step odometry error, as visual-inertial or wheel odometry makes it.

    A true step ``(dx, dy, dtheta)`` (metres, radians) of length ``d = |(dx, dy)|`` gets
    independent Gaussian noise with sigma ``trans_rel * d + trans_abs_m`` on ``dx`` and ``dy``
    and ``rot_rel * |dtheta| + rot_per_m * d + rot_abs_rad`` on ``dtheta``, then ``bias``
    (``dx_m, dy_m, dtheta_rad``, added to every step: a drift)."""

    trans_rel: float = 0.05
    trans_abs_m: float = 0.01
    rot_rel: float = 0.05
    rot_per_m: float = 0.0
    rot_abs_rad: float = math.radians(1.0)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def check(self) -> "OdometryNoise":
        for name in ("trans_rel", "trans_abs_m", "rot_rel", "rot_per_m", "rot_abs_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"odometry noise {name} must be a finite number >= 0, got {v}")
        if len(self.bias) != 3 or not all(math.isfinite(v) for v in self.bias):
            raise InputError(f"odometry bias must be 3 finite numbers (dx_m, dy_m, dtheta_rad), got {self.bias}")
        return self

    def sigmas(self, steps_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Translation and rotation sigma ``[K]`` of true steps ``[K, 3]``."""
        d = np.hypot(steps_m[:, 0], steps_m[:, 1])
        return (self.trans_rel * d + self.trans_abs_m,
                self.rot_rel * np.abs(steps_m[:, 2]) + self.rot_per_m * d + self.rot_abs_rad)

    def apply(self, steps_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy odometry ``[K, 3]`` of true steps ``[K, 3]``; ``dtheta`` in ``(-pi, pi]``."""
        s_t, s_r = self.sigmas(steps_m)
        noisy = steps_m + rng.standard_normal(steps_m.shape) * np.stack([s_t, s_t, s_r], 1) + np.asarray(self.bias)
        noisy[:, 2] = geometry.wrap_to_pi(noisy[:, 2])
        return noisy


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """Camera walks of the synthetic world (lengths in metres, angles in degrees)."""

    walks: int = 0  # per scene of ``splits``; 0 = no sequences
    frames: int = 16
    splits: tuple[str, ...] = ("val", "test")
    step_m: tuple[float, float] = (0.2, 0.5)  # straight-line distance between consecutive frames
    grid_m: float = 0.1  # cell of the route planner
    wall_clearance_m: float = 0.25  # route points stay this far from walls (doors are >= 0.7 m)
    furniture_clearance_m: float = 0.2
    min_step_clearance_m: float = 0.1  # every point of a straight step stays this far from obstacles
    comfort_m: float = 0.5  # below this much clearance beyond the minimum, moves cost more
    comfort_weight: float = 2.0  # cost factor 1 + comfort_weight at zero spare clearance
    smooth_iterations: int = 25
    min_goal_m: float = 2.0  # goals at least this far away (straight line) while there are such cells
    look_amplitude_deg: tuple[float, float] = (0.0, 25.0)  # per look-around sinusoid
    look_wavelength_m: tuple[float, float] = (1.5, 6.0)
    look_components: int = 2
    kidnap_share: float = 0.0  # share of the walks that jump to another room once
    kidnap_window: tuple[float, float] = (0.3, 0.7)  # the jump frame, as a share of the frames
    per_walk_conditions: tuple[str, ...] = ("camera_height", "white_balance", "noise_sigma")  # one camera
    odometry: OdometryNoise = OdometryNoise()
    max_tries: int = 30  # walks drawn before a scene is given up

    def check(self) -> "TrajectoryConfig":
        if self.walks < 0:
            raise InputError(f"--trajectories must be >= 0, got {self.walks}")
        if self.frames < 2:
            raise InputError(f"--frames must be >= 2, got {self.frames}")
        bad = sorted(set(self.splits) - set(SPLITS))
        if bad or not self.splits or len(set(self.splits)) != len(self.splits):
            raise InputError(f"--trajectory-splits must be distinct names among {', '.join(SPLITS)}, "
                             f"got {','.join(self.splits)}")
        lo, hi = self.step_m
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise InputError(f"--step-m must be 0 < MIN <= MAX, got {lo} {hi}")
        if not 0.0 <= self.kidnap_share <= 1.0:
            raise InputError(f"--kidnap-share must lie in [0, 1], got {self.kidnap_share}")
        a, b = self.kidnap_window
        if not 0.0 <= a <= b <= 1.0:
            raise InputError(f"kidnap_window must be 0 <= a <= b <= 1, got {a} {b}")
        unknown = set(self.per_walk_conditions) - {f.name for f in dataclasses.fields(ViewConditions)}
        if unknown:
            raise InputError(f"per_walk_conditions names unknown view conditions {sorted(unknown)}")
        if not (self.grid_m > 0 and self.min_step_clearance_m <= min(self.wall_clearance_m, self.furniture_clearance_m)):
            raise InputError("grid_m must be > 0 and min_step_clearance_m at most the route clearances")
        self.odometry.check()
        return self

    def kidnapped(self, ordinal: int) -> bool:
        """Whether the walk with this ordinal (over the whole dataset) jumps: exactly
        ``floor(n * kidnap_share)`` of the first ``n`` walks do, spread evenly."""
        p = self.kidnap_share
        return math.floor((ordinal + 1) * p + 1e-9) > math.floor(ordinal * p + 1e-9)


@dataclasses.dataclass(frozen=True, eq=False)
class Walk:
    """A camera walk: poses ``[F, 3]`` in map pixels (x, y, theta), the jump frame (or ``None``),
    and ``believed``: the pose ``[3]`` the walker would have reached at the jump frame without
    the jump (where the odometry of that step points)."""

    poses: np.ndarray
    kidnap_frame: int | None = None
    believed: np.ndarray | None = None


class WalkSpace:
    """A house's free space for walks: clearance rasters (metres, per map pixel) and the planner grid."""

    def __init__(self, house: House, cfg: TrajectoryConfig):
        fp = house.floorplan
        self.cfg = cfg
        self.res = fp.resolution
        h, w = fp.height_px, fp.width_px
        walkable = room_free_space(fp, render_gray(fp))
        d_wall = cv2.distanceTransform(walkable.astype(np.uint8), cv2.DIST_L2, 5) * fp.resolution
        if len(house.furniture):
            furn = polygon_mask(list(house.furniture), fp.resolution, h, w)
            d_furn = cv2.distanceTransform((~furn).astype(np.uint8), cv2.DIST_L2, 5) * fp.resolution
        else:
            d_furn = np.full((h, w), np.inf, np.float32)
        self.clearance = np.minimum(d_wall, d_furn)  # to the nearest obstacle
        self.spare = np.minimum(d_wall - cfg.wall_clearance_m, d_furn - cfg.furniture_clearance_m)
        g = cfg.grid_m
        self.shape = (int(h * fp.resolution // g), int(w * fp.resolution // g))
        rows, cols = np.mgrid[: self.shape[0], : self.shape[1]]
        self.centres = np.stack([(cols + 0.5) * g, (rows + 0.5) * g], -1)  # [R, C, 2] metres
        spare = self.at(self.spare, self.centres)
        n, comp = cv2.connectedComponents((spare >= 0).astype(np.uint8), connectivity=8)
        if n < 2:
            raise InputError(f"no free space {cfg.wall_clearance_m} m from the walls and "
                             f"{cfg.furniture_clearance_m} m from the furniture for a camera walk")
        largest = 1 + int(np.argmax(np.bincount(comp.ravel())[1:]))
        self.allowed = comp == largest
        self.cells = np.flatnonzero(self.allowed)
        self.cost = 1.0 + cfg.comfort_weight * np.clip((cfg.comfort_m - spare) / cfg.comfort_m, 0.0, 1.0)
        room = np.full(self.shape, -1, np.int64)
        for r, poly in enumerate(fp.rooms):
            room[polygon_mask([poly], g, *self.shape) & (room < 0)] = r
        self.room = room
        self._ok = self.allowed.ravel().tolist()
        self._cost = self.cost.ravel().tolist()

    def at(self, raster: np.ndarray, pts_m: np.ndarray) -> np.ndarray:
        """``raster`` at the map pixels holding metric points ``[..., 2]`` (clipped to the map)."""
        h, w = raster.shape
        c = np.clip(np.floor(pts_m[..., 0] / self.res).astype(np.int64), 0, w - 1)
        r = np.clip(np.floor(pts_m[..., 1] / self.res).astype(np.int64), 0, h - 1)
        return raster[r, c]

    def cell_of(self, pt_m: np.ndarray) -> int:
        """The allowed grid cell (flat index) nearest to a point."""
        d = np.hypot(*(self.centres.reshape(-1, 2)[self.cells] - pt_m).T)
        return int(self.cells[int(np.argmin(d))])

    def random_point(self, rng: np.random.Generator, cells: np.ndarray | None = None) -> np.ndarray:
        """A point (metres) uniform in a random allowed cell (of ``cells``), where it keeps the clearances."""
        pool = self.cells if cells is None or not len(cells) else cells
        centre = self.centres.reshape(-1, 2)[int(pool[int(rng.integers(len(pool)))])]
        pt = centre + rng.uniform(-0.5, 0.5, 2) * self.cfg.grid_m
        return pt if self.at(self.spare, pt) >= 0 else centre

    def goal_cells(self, pt_m: np.ndarray) -> np.ndarray:
        """Allowed cells at least ``min_goal_m`` away (or half the farthest distance, if none is)."""
        d = np.hypot(*(self.centres.reshape(-1, 2)[self.cells] - pt_m).T)
        far = self.cells[d >= min(self.cfg.min_goal_m, 0.5 * float(d.max()))]
        return far if len(far) else self.cells

    def room_at(self, pt_m: np.ndarray) -> int:
        """The room of the grid cell holding a point (-1: none, e.g. a door passage)."""
        r, c = (min(max(int(v // self.cfg.grid_m), 0), n - 1) for v, n in zip(pt_m[::-1], self.shape))
        return int(self.room[r, c])

    def jump_cells(self, pt_m: np.ndarray) -> np.ndarray:
        """Where a kidnapped camera may land: allowed cells in another room than the point's (in a
        one-room house, at least ``KIDNAP_MIN_DISTANCE_M`` away)."""
        here = self.room_at(pt_m)
        rooms = self.room.ravel()[self.cells]
        other = self.cells[(rooms >= 0) & (rooms != here)]
        if len(other):
            return other
        d = np.hypot(*(self.centres.reshape(-1, 2)[self.cells] - pt_m).T)
        return self.cells[d >= KIDNAP_MIN_DISTANCE_M]

    def astar(self, start: int, goal: int) -> list[int] | None:
        """Cheapest 8-neighbour path of allowed cells (flat indices) from ``start`` to ``goal``."""
        rows, cols = self.shape
        ok, cost = self._ok, self._cost
        gr, gc = divmod(goal, cols)

        def h(v: int) -> float:  # octile distance: admissible, every move costs >= its length
            dr, dc = abs(v // cols - gr), abs(v % cols - gc)
            return max(dr, dc) + (math.sqrt(2.0) - 1.0) * min(dr, dc)

        best = {start: 0.0}
        parent = {start: -1}
        heap = [(h(start), start)]
        done = set()
        while heap:
            _, u = heapq.heappop(heap)
            if u == goal:
                path = [u]
                while parent[path[-1]] >= 0:
                    path.append(parent[path[-1]])
                return path[::-1]
            if u in done:
                continue
            done.add(u)
            ur, uc = divmod(u, cols)
            gu, cu = best[u], cost[u]
            for dr, dc, length in MOVES:
                r, c = ur + dr, uc + dc
                if 0 <= r < rows and 0 <= c < cols:
                    v = r * cols + c
                    if ok[v] and v not in done:
                        g = gu + length * 0.5 * (cu + cost[v])
                        if g < best.get(v, math.inf):
                            best[v] = g
                            parent[v] = u
                            heapq.heappush(heap, (g + h(v), v))
        return None

    def leg(self, start_m: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """A smoothed route ``[M, 2]`` (metres) from ``start_m`` to a random goal."""
        goals = self.goal_cells(start_m)
        cells = self.astar(self.cell_of(start_m), int(goals[int(rng.integers(len(goals)))]))
        if cells is None or len(cells) < 2:
            return None
        pts = self.centres.reshape(-1, 2)[cells].copy()
        pts[0] = start_m
        for _ in range(self.cfg.smooth_iterations):
            moved = pts.copy()
            moved[1:-1] += SMOOTH_RATE * (0.5 * (pts[:-2] + pts[2:]) - pts[1:-1])
            pts = np.where((self.at(self.spare, moved) >= 0)[:, None], moved, pts)
        return pts

    def step_is_clear(self, a_m: np.ndarray, b_m: np.ndarray) -> bool:
        """Whether every point of the straight step ``a -> b`` keeps ``min_step_clearance_m``."""
        n = int(math.ceil(float(np.hypot(*(b_m - a_m))) / (0.5 * self.res))) + 1
        pts = a_m + np.linspace(0.0, 1.0, n)[:, None] * (b_m - a_m)
        return bool(np.all(self.at(self.clearance, pts) >= self.cfg.min_step_clearance_m))


class _Route:
    """The polyline a walker follows, extended by a new leg whenever it runs out."""

    def __init__(self, space: WalkSpace, start_m: np.ndarray, rng: np.random.Generator):
        self.space, self.rng = space, rng
        self.pts = start_m[None].copy()
        self.arc = np.zeros(1)
        self.legs = 0

    def extend_to(self, length: float) -> bool:
        """Add legs until the route is at least ``length`` long; False when that fails."""
        while self.arc[-1] < length:
            if self.legs >= MAX_LEGS:
                return False
            leg = self.space.leg(self.pts[-1], self.rng)
            self.legs += 1
            if leg is None:
                continue
            seg = np.hypot(*np.diff(leg, axis=0).T)
            self.pts = np.concatenate([self.pts, leg[1:]])
            self.arc = np.concatenate([self.arc, self.arc[-1] + np.cumsum(seg)])
        return True

    def point(self, s: float) -> np.ndarray:
        return np.stack([np.interp(s, self.arc, self.pts[:, 0]), np.interp(s, self.arc, self.pts[:, 1])])

    def heading(self, s: float) -> float | None:
        """Direction of travel at arc length ``s`` (towards the route ``HEADING_LOOKAHEAD_M`` on)."""
        if not self.extend_to(s + HEADING_LOOKAHEAD_M):
            return None
        d = self.point(s + HEADING_LOOKAHEAD_M) - self.point(s)
        return math.atan2(d[1], d[0])

    def advance(self, s: float, dist: float) -> float | None:
        """Arc length of the first route point after ``s`` at straight-line distance ``dist``
        from the point at ``s``; None when the route cannot be extended."""
        here = self.point(s)
        i = max(0, int(np.searchsorted(self.arc, s, side="right")) - 1)
        while True:
            if i + 1 >= len(self.pts) and not self.extend_to(self.arc[-1] + dist):
                return None
            a, b = self.pts[i], self.pts[i + 1]
            v, w = b - a, a - here
            vv = float(v @ v)
            if vv > 0:
                wv, ww = float(w @ v), float(w @ w)
                disc = wv * wv - vv * (ww - dist * dist)
                if disc >= 0:
                    t = (-wv + math.sqrt(disc)) / vv  # where the segment leaves the circle
                    if 0.0 <= t <= 1.0 and self.arc[i] + t * (self.arc[i + 1] - self.arc[i]) > s:
                        return float(self.arc[i] + t * (self.arc[i + 1] - self.arc[i]))
            i += 1


def _look_around(cfg: TrajectoryConfig, rng: np.random.Generator):
    """A smooth heading offset (radians) as a function of the distance walked."""
    amp = np.radians(rng.uniform(*cfg.look_amplitude_deg, cfg.look_components))
    wavelength = rng.uniform(*cfg.look_wavelength_m, cfg.look_components)
    phase = rng.uniform(0.0, 2 * math.pi, cfg.look_components)
    return lambda s: float(np.sum(amp * np.sin(2 * math.pi * s / wavelength + phase)))


def _try_walk(space: WalkSpace, cfg: TrajectoryConfig, kidnap: bool, rng: np.random.Generator) -> Walk | None:
    frames = cfg.frames
    look = _look_around(cfg, rng)
    jump_at = None
    if kidnap:
        lo, hi = cfg.kidnap_window
        jump_at = int(np.clip(round(rng.uniform(lo, hi) * (frames - 1)), 1, frames - 1))
    route = _Route(space, space.random_point(rng), rng)
    s = walked = 0.0
    poses, believed = [], None
    for k in range(frames):
        if k:
            step = float(rng.uniform(*cfg.step_m))
            s_next = route.advance(s, step)
            if s_next is None:
                return None
            walked += step
            if k == jump_at:
                heading = route.heading(s_next)
                if heading is None:
                    return None
                p = route.point(s_next) / space.res
                believed = np.array([p[0], p[1], geometry.wrap_angle(heading + look(walked))])
                route = _Route(space, space.random_point(rng, space.jump_cells(route.point(s))), rng)
                s_next = 0.0
            s = s_next
        heading = route.heading(s)
        if heading is None:
            return None
        p = route.point(s) / space.res
        poses.append([p[0], p[1], geometry.wrap_angle(heading + look(walked))])
    poses = np.asarray(poses)
    xy_m = poses[:, :2] * space.res
    for k in range(frames - 1):
        if k + 1 != jump_at and not space.step_is_clear(xy_m[k], xy_m[k + 1]):
            return None
    return Walk(poses=poses, kidnap_frame=jump_at, believed=believed)


def sample_walk(space: WalkSpace, cfg: TrajectoryConfig, kidnap: bool, rng: np.random.Generator) -> Walk:
    """One walk of ``cfg.frames`` frames (see the module docstring); redrawn up to ``max_tries`` times."""
    for _ in range(cfg.max_tries):
        walk = _try_walk(space, cfg, kidnap, rng)
        if walk is not None:
            return walk
    raise InputError(f"no camera walk of {cfg.frames} frames keeps {cfg.min_step_clearance_m} m from walls "
                     f"and furniture in {cfg.max_tries} tries (rooms too small or cluttered?)")


def walk_conditions(cfg: TrajectoryConfig, view: ViewConfig, rng: np.random.Generator) -> list[ViewConditions]:
    """Per-frame camera conditions: drawn like a single view's, except ``per_walk_conditions``
    (one person's camera: height, white balance, sensor noise), which are drawn once per walk."""
    base = view.sample(rng)
    keep = {name: getattr(base, name) for name in cfg.per_walk_conditions}
    return [dataclasses.replace(view.sample(rng), **keep) for _ in range(cfg.frames)]


def render_walk(geo: SceneGeometry, walk: Walk, camera: Camera, conds: list[ViewConditions]) -> list[View]:
    """Every frame of a walk, with the renderer of the single views."""
    return [render_view(geo, p, camera, c) for p, c in zip(walk.poses, conds)]


def true_steps_m(poses_px: np.ndarray, resolution: float, walk: Walk) -> np.ndarray:
    """Noise-free odometry ``[F-1, 3]`` (dx_m, dy_m, dtheta_rad in ``(-pi, pi]``) between
    consecutive poses ``[F, 3]``; the jump step points at ``walk.believed``."""
    targets = np.array(poses_px[1:], dtype=np.float64)
    if walk.kidnap_frame is not None:
        targets[walk.kidnap_frame - 1] = walk.believed
    rel = geometry.relative(np.asarray(poses_px[:-1], dtype=np.float64), targets)
    return np.stack([rel[:, 0] * resolution, rel[:, 1] * resolution, geometry.wrap_to_pi(rel[:, 2])], 1)
