"""Perspective views of a house by per-azimuth ray casting (vectorised NumPy).

Walls are vertical and floors/ceilings horizontal, so one horizontal ray per azimuth gives the
wall a whole image column sees; every pixel then only needs its azimuth and elevation. The
camera may roll and pitch a little: each pixel's ray is rotated into the gravity frame
(F3Loc's ``gravity_align`` convention, so ``gravity_align(rgb, roll, pitch)`` levels it) and
reads the ray table of its azimuth. Per view:

1. cast ``n_bins`` horizontal rays over the azimuths the image covers against the walls, the
   door openings (lintel faces above each door) and the furniture footprints;
2. per pixel, height of the wall hit ``Y = h + r * tan(elevation)`` decides wall / floor /
   ceiling; walls get their room's material (texture in (along-wall, height) metres), window
   panes between sill and top, door frames, baseboards; floors are textured in map metres by
   the room under them;
3. lintels, door soffits and furniture boxes (front faces and tops) are painted with a
   z-buffer; then light (a key direction per house, per-room level, distance fall-off),
   exposure, white balance and sensor noise.

``View.depth40`` is the floorplan depth of F3Loc (walls only, z-depth, columns uniform in pixel
space, column 0 along ``theta + fov/2``) from the vector geometry the photo is rendered from;
:func:`cf2loc_jax.floorplan.rays.depth_columns` on the rasterised ``map.png`` (what the writer stores, as
F3Loc does) agrees with it to about half a pixel. The camera's handedness follows F3Loc/S3D: the
map frame is read as a right-handed world (x east, y north), so the image's left edge looks
along ``theta + fov/2``.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from cf2loc_jax.floorplan import rays
from cf2loc_jax.floorplan.plan import LABEL_DOOR, LABEL_WALL, LABEL_WINDOW, Floorplan
from cf2loc_jax.floorplan.geometry import opening_boxes, polygon_mask
from cf2loc_jax.synthetic.houses import House, house_from_floorplan, point_in_polygon

F32 = np.float32
FRAME_M = 0.07  # width of door and window frames
BASEBOARD_M = 0.08
ROOM_RASTER_M = 0.05  # cell of the room-id lookup used for floor materials
MAX_RANGE_M = rays.DEFAULT_MAX_DEPTH_M


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole camera: image size, horizontal field of view (square pixels, centred)."""

    height_px: int = 360
    width_px: int = 640
    fov_deg: float = rays.DEFAULT_FOV_DEG

    @property
    def focal_px(self) -> float:
        return self.width_px / 2.0 / math.tan(math.radians(self.fov_deg) / 2.0)


@dataclasses.dataclass(frozen=True)
class ViewConditions:
    """What varies per photo besides the pose (angles in radians, heights in metres)."""

    camera_height: float = 1.5
    roll: float = 0.0
    pitch: float = 0.0
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise_sigma: float = 0.0  # uint8 units
    noise_seed: int = 0


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """Ranges the writer samples :class:`ViewConditions` from (issue 2 §4)."""

    camera_height_m: tuple[float, float] = (1.2, 1.7)
    roll_sigma_deg: float = 1.0
    pitch_sigma_deg: float = 2.0
    exposure: tuple[float, float] = (0.75, 1.2)
    white_balance: float = 0.06
    noise_sigma: tuple[float, float] = (1.0, 4.0)

    def sample(self, rng: np.random.Generator) -> ViewConditions:
        clip = lambda s: float(np.clip(rng.normal(0.0, s), -3 * s, 3 * s))  # noqa: E731
        return ViewConditions(
            camera_height=float(rng.uniform(*self.camera_height_m)),
            roll=math.radians(clip(self.roll_sigma_deg)),
            pitch=math.radians(clip(self.pitch_sigma_deg)),
            exposure=float(rng.uniform(*self.exposure)),
            white_balance=tuple(float(v) for v in 1.0 + rng.uniform(-self.white_balance, self.white_balance, 3)),
            noise_sigma=float(rng.uniform(*self.noise_sigma)),
            noise_seed=int(rng.integers(2**31)),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One rendered photo and its ground truth (metres; 40 = ``num_columns``)."""

    rgb: np.ndarray  # uint8 [H, W, 3]
    depth40: np.ndarray  # [40] floorplan z-depth (walls only), F3Loc's depth40
    scene_depth40: np.ndarray  # [40] z-depth to the first wall or furniture footprint
    labels40: np.ndarray  # uint8 [40]: floorplan.LABEL_WALL / LABEL_DOOR / LABEL_WINDOW
    occluded40: np.ndarray  # bool [40]: furniture stands in front of the wall


def gravity_rotation(roll: float, pitch: float) -> np.ndarray:
    """``R_gc`` (camera -> gravity-aligned camera frame, x right, y down, z forward) in the
    convention of F3Loc's ``utils.gravity_align``."""
    p = -pitch
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(p), math.sin(p)
    r_x = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    r_z = np.array([[cr, sr, 0], [-sr, cr, 0], [0, 0, 1]])
    return (r_z @ r_x).T


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _hits(origin: np.ndarray, dirs: np.ndarray, p0: np.ndarray, d: np.ndarray):
    """Ray/segment intersections: ranges ``t`` ``[B, N]`` (inf on a miss) and the parameter
    ``u`` in [0, 1] along each segment ``p0 + u * d``."""
    denom = _cross(dirs[:, None, :], d[None, :, :])
    w = (p0 - origin)[None, :, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(w, d[None, :, :]) / denom
        u = _cross(w, dirs[:, None, :]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= -1e-9) & (u <= 1 + 1e-9)
    return np.where(ok, t, np.inf), u


class SceneGeometry:
    """A house compiled for rendering: arrays reused by every view of it."""

    def __init__(self, house: House):
        fp = house.floorplan
        self.house = house
        self.fp = fp
        app = house.appearance
        w = fp.walls
        self.p0 = w[:, 0]
        self.d = w[:, 1] - w[:, 0]
        self.length = np.hypot(self.d[:, 0], self.d[:, 1])
        self.normal = np.stack([-self.d[:, 1], self.d[:, 0]], 1) / self.length[:, None]
        # Material of each wall side: the room a point just off that side lies in (-1: none,
        # e.g. the jamb caps across the wall at a door, which get the frame colour).
        mid = self.p0 + 0.5 * self.d
        side = np.full((len(w), 2), -1, dtype=np.int64)
        for k, sgn in enumerate((1.0, -1.0)):
            pts = mid + sgn * 0.03 * self.normal
            for r, poly in enumerate(fp.rooms):
                side[point_in_polygon(pts, poly) & (side[:, k] < 0), k] = r
        self.side_room = side
        # Wall ends at a door jamb get a frame strip.
        corners = np.concatenate(opening_boxes(fp.doors, fp.wall_thickness)) if len(fp.doors) else np.zeros((0, 2))
        self.jamb = np.zeros((len(w), 2), dtype=bool)
        if len(corners):
            for k in (0, 1):
                dist = np.hypot(*(w[:, k, None, :] - corners[None]).transpose(2, 0, 1))
                self.jamb[:, k] = dist.min(1) < 0.01 + fp.resolution
        # Windows as intervals on the walls that carry them.
        tol = fp.wall_thickness / 2 + 0.02
        entries = []
        for wi, s in enumerate(fp.windows):
            dw = (s[1] - s[0]) / np.hypot(*(s[1] - s[0]))
            for i in range(len(w)):
                e = self.d[i] / self.length[i]
                if abs(_cross(dw, e)) > 0.035 or abs(_cross(e, s.mean(0) - self.p0[i])) > tol:
                    continue
                a, b = sorted(float(np.dot(x - self.p0[i], e)) for x in s)
                a, b = max(a, 0.0), min(b, self.length[i])
                if b - a > 0.05:
                    entries.append((i, a, b))
        self.win = np.array(entries, dtype=np.float64).reshape(-1, 3)
        # Door openings: the two faces of each door box, for lintels and soffits.
        self.doors = fp.doors
        if len(fp.doors):
            boxes = np.stack(opening_boxes(fp.doors, max(fp.wall_thickness, 1e-3)))
            self.door_faces = np.stack([boxes[:, [0, 1]], boxes[:, [3, 2]]], 1)  # [D, 2, 2, 2]
        else:
            self.door_faces = np.zeros((0, 2, 2, 2))
        # Furniture footprints as edges.
        self.furn = house.furniture
        self.furn_h = house.furniture_height
        self.furn_edges = np.stack([self.furn, np.roll(self.furn, -1, 1)], 2).reshape(-1, 2, 2) if len(self.furn) else np.zeros((0, 2, 2))
        # Room id raster (nearest room for cells outside all rooms, e.g. under door gaps).
        cell = ROOM_RASTER_M
        hh, ww = int(math.ceil(fp.height_m / cell)) + 1, int(math.ceil(fp.width_m / cell)) + 1
        ids = np.zeros((hh, ww), dtype=np.int32)
        for r, poly in enumerate(fp.rooms):
            ids[polygon_mask([poly], cell, hh, ww) & (ids == 0)] = r + 1
        ids = _fill_nearest(ids)
        self.room_raster = ids - 1
        n_rooms = max(1, len(fp.rooms))
        self.wall_mat = _pad_rows(app.wall, n_rooms).astype(F32)
        self.floor_mat = _pad_rows(app.floor, n_rooms).astype(F32)
        self.light = np.resize(np.asarray(app.light, dtype=np.float64), n_rooms) if len(app.light) else np.ones(n_rooms)
        self.key = np.array([math.cos(app.light_azimuth), math.sin(app.light_azimuth)])

    def room_at(self, pts: np.ndarray) -> np.ndarray:
        """Room index under metric points ``[..., 2]`` (nearest room off the rooms)."""
        h, w = self.room_raster.shape
        ix = np.clip((pts[..., 0] / ROOM_RASTER_M).astype(np.int64), 0, w - 1)
        iy = np.clip((pts[..., 1] / ROOM_RASTER_M).astype(np.int64), 0, h - 1)
        return self.room_raster[iy, ix]

    # ----------------------------------------------------------------- floorplan rays

    def cast_walls(self, origin: np.ndarray, angles: np.ndarray):
        """Nearest wall along each angle: range (``MAX_RANGE_M`` on a miss), wall index, u."""
        dirs = np.stack([np.cos(angles), np.sin(angles)], 1)
        t, u = _hits(origin, dirs, self.p0, self.d)
        idx = np.argmin(t, axis=1)
        rng = t[np.arange(len(t)), idx]
        hit = np.isfinite(rng)
        return np.where(hit, rng, MAX_RANGE_M), np.where(hit, idx, -1), u[np.arange(len(t)), idx], dirs

    def columns(self, pose_px: np.ndarray, num: int = rays.DEFAULT_NUM_COLUMNS, fov_deg: float = rays.DEFAULT_FOV_DEG):
        """depth40, scene_depth40, labels40, occluded40 for one pose (pixels)."""
        origin = np.asarray(pose_px[:2], dtype=np.float64) * self.fp.resolution
        rel = rays.column_angles(num, fov_deg)
        rng, idx, u, dirs = self.cast_walls(origin, pose_px[2] + rel)
        labels = np.full(num, LABEL_WALL, dtype=np.uint8)
        if len(self.win):
            s = u * self.length[idx]
            for wi, a, b in self.win:
                labels[(idx == int(wi)) & (s >= a) & (s <= b)] = LABEL_WINDOW
        if len(self.doors):
            td, _ = _hits(origin, dirs, self.doors[:, 0], self.doors[:, 1] - self.doors[:, 0])
            labels[td.min(1) < rng] = LABEL_DOOR
        scene = rng.copy()
        if len(self.furn_edges):
            tf, _ = _hits(origin, dirs, self.furn_edges[:, 0], self.furn_edges[:, 1] - self.furn_edges[:, 0])
            scene = np.minimum(scene, tf.min(1))
        cos = np.cos(rel)
        return rng * cos, scene * cos, labels, scene < rng


def _pad_rows(m: np.ndarray, n: int) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if len(m) >= n:
        return m
    filler = np.zeros((n - len(m), m.shape[1]))
    filler[:, :3] = 0.8
    filler[:, [4, 6, 8]] = 1.0
    return np.concatenate([m, filler])


def _fill_nearest(ids: np.ndarray) -> np.ndarray:
    """Give cells labelled 0 the label of a nearby labelled cell (repeated max-dilation)."""
    out = ids.astype(np.uint8) if ids.max() < 255 else ids.astype(np.uint16)
    for _ in range(64):
        hole = out == 0
        if not hole.any():
            break
        grown = cv2.dilate(out, np.ones((3, 3), np.uint8))
        out = np.where(hole, grown, out)
        if np.array_equal(hole, out == 0):
            break
    return out.astype(np.int32)


# --------------------------------------------------------------------------- pixels


def _canvas(camera: Camera, roll: float, pitch: float):
    """The gravity-aligned canvas that covers the tilted image, and the warp from it.

    Returns (width, height, principal point (cx, cy), 3x3 map from image to canvas pixels or
    ``None`` when the camera is level).
    """
    w, h, f = camera.width_px, camera.height_px, camera.focal_px
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    if roll == 0.0 and pitch == 0.0:
        return w, h, (w / 2, h / 2), None
    m = k @ gravity_rotation(roll, pitch) @ np.linalg.inv(k)
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64).T
    p = m @ corners
    p = p[:2] / p[2]
    left = int(math.ceil(max(0.0, -p[0].min()))) + 2
    top = int(math.ceil(max(0.0, -p[1].min()))) + 2
    right = int(math.ceil(max(0.0, p[0].max() - w))) + 2
    bottom = int(math.ceil(max(0.0, p[1].max() - h))) + 2
    shift = np.array([[1, 0, left], [0, 1, top], [0, 0, 1.0]])
    return w + left + right, h + top + bottom, (w / 2 + left, h / 2 + top), shift @ m


def _hash01(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663)
    return ((h & 1023).astype(F32) / 1023.0) - 0.5


def _texture(mat: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The procedural factor of ``houses.MATERIAL_COLUMNS``; ``mat[..., k]``, ``u`` and ``v``
    broadcast against each other. Terms whose amplitude is zero everywhere are skipped."""
    col = lambda k: mat[..., k]  # noqa: E731
    f = np.ones(np.broadcast_shapes(u.shape, v.shape, mat.shape[:-1]), dtype=F32)
    if np.any(col(3)):
        f += col(3) * np.sign(np.sin(u * F32(2 * np.pi) / col(4)))
    if np.any(col(5)):
        f += col(5) * np.sign(np.sin(v * F32(2 * np.pi) / col(6)))
    if np.any(col(7)):
        gu, gv = u / col(8), v / col(8)
        f -= col(7) * ((gu - np.floor(gu) < 0.04) | (gv - np.floor(gv) < 0.04))
    if np.any(col(9)):
        f += col(9) * _hash01(np.floor(u / col(4)), np.floor(v / col(6)))
    if np.any(col(10)):
        f += col(10) * (v < col(11))
    return f


def render_view(
    house: House | Floorplan | SceneGeometry,
    pose_px: np.ndarray,
    camera: Camera = Camera(),
    conditions: ViewConditions = ViewConditions(),
    num_columns: int = rays.DEFAULT_NUM_COLUMNS,
) -> View:
    """Render the photo a camera at ``pose_px`` (x_px, y_px, theta) takes in ``house``.

    A plain :class:`Floorplan` is rendered with random materials (seed 0) and no furniture.
    Pass a :class:`SceneGeometry` to reuse the compiled arrays across views.
    """
    if isinstance(house, Floorplan):
        house = house_from_floorplan(house)
    geo = house if isinstance(house, SceneGeometry) else SceneGeometry(house)
    rgb = _render_rgb(geo, np.asarray(pose_px, dtype=np.float64).reshape(3), camera, conditions)
    depth, scene_depth, labels, occl = geo.columns(np.asarray(pose_px, dtype=np.float64).reshape(3),
                                                   num_columns, camera.fov_deg)
    return View(rgb=rgb, depth40=depth, scene_depth40=scene_depth, labels40=labels, occluded40=occl)


def _render_rgb(geo: SceneGeometry, pose: np.ndarray, camera: Camera, cond: ViewConditions) -> np.ndarray:
    hs, app = geo.house, geo.house.appearance
    f = camera.focal_px
    origin = pose[:2] * geo.fp.resolution
    h_cam, h_ceil = F32(cond.camera_height), F32(hs.ceiling_height)
    cw, ch, (cx, cy), warp = _canvas(camera, cond.roll, cond.pitch)
    # Canvas columns: x = tan of the angle to the right of the heading; rows: y = down.
    xj = ((np.arange(cw) + 0.5 - cx) / f)
    yv = ((np.arange(ch, dtype=F32) + F32(0.5) - F32(cy)) / F32(f))[:, None]
    fwd = np.array([math.cos(pose[2]), math.sin(pose[2])])
    right = np.array([math.sin(pose[2]), -math.cos(pose[2])])  # column 0 looks along theta + fov/2
    # 1. One horizontal ray per canvas column.
    r, widx, u, dirs = geo.cast_walls(origin, pose[2] - np.arctan(xj))
    cosa = 1.0 / np.sqrt(1.0 + xj**2)
    z = (r * cosa).astype(F32)[None, :]  # z-depth of the wall, per column
    s = (u * geo.length[widx]).astype(F32)[None, :]
    cam_side = np.where(_cross(geo.d[widx], origin - geo.p0[widx]) > 0, 0, 1)
    room = geo.side_room[widx, cam_side]
    frame_col = room < 0
    roomc = np.maximum(room, 0)
    # |n . key| keeps the shading of rotated, mirrored or repeated rooms equal.
    light_w = (0.72 + 0.28 * np.abs(geo.normal[widx] @ geo.key)) * geo.light[roomc] / np.sqrt(1 + (r / 9.0) ** 2)
    wall_mat = np.where(frame_col[:, None], _FRAME_MATERIAL, geo.wall_mat[roomc])
    wall_rgb = np.where(frame_col[:, None], app.frame[None, :], wall_mat[:, :3]).astype(F32)
    jamb_d = np.minimum(np.where(geo.jamb[widx, 0], s[0], np.inf), np.where(geo.jamb[widx, 1], geo.length[widx] - s[0], np.inf))

    # 2. Walls, floor and ceiling.
    y_wall = h_cam - yv * z  # height where each pixel's ray meets the wall
    floor = y_wall < 0
    ceil = y_wall > h_ceil
    wall = ~(floor | ceil)
    with np.errstate(divide="ignore"):
        z_floor = np.where(yv > 0, h_cam / yv, np.inf).astype(F32)
        z_ceil = np.where(yv < 0, (h_ceil - h_cam) / -yv, np.inf).astype(F32)
    zbuf = np.where(floor, z_floor, np.where(ceil, z_ceil, z))
    tex = _texture(wall_mat.astype(F32)[None], s, y_wall)
    img = wall_rgb[None] * (tex * light_w.astype(F32)[None, :])[..., None]
    if len(geo.win):
        win_id = np.full(cw, -1, dtype=np.int64)
        win_s = np.zeros(cw, dtype=F32)
        for k, (wi, a, b) in enumerate(geo.win):
            m = (widx == int(wi)) & (s[0] >= a) & (s[0] <= b)
            win_id[m] = k
            win_s[m] = s[0][m] - a
        cols = np.nonzero(win_id >= 0)[0]
        if cols.size:
            sl = slice(cols[0], cols[-1] + 1)
            wl = (geo.win[np.maximum(win_id[sl], 0), 2] - geo.win[np.maximum(win_id[sl], 0), 1]).astype(F32)[None]
            ws = win_s[sl][None]
            yw = y_wall[:, sl]
            in_win = (win_id[sl] >= 0)[None] & (yw >= hs.window_sill) & (yw <= hs.window_top)
            edge = (ws < 0.05) | (ws > wl - 0.05) | (np.abs(ws - wl / 2) < 0.025)
            frame = in_win & (edge | (yw < hs.window_sill + 0.05) | (yw > hs.window_top - 0.05))
            # The outside: sky above the horizon (brighter upwards), ground below it.
            up = np.broadcast_to(np.clip(-yv * 2.0, -1.0, 1.0), yw.shape)
            sky = np.where((up > 0)[..., None], _SKY + up[..., None] * _SKY_GRADIENT, _GROUND)
            patch = img[:, sl]
            patch[:] = np.where((in_win & ~frame)[..., None], sky, patch)
            patch[frame] = F32(0.93)
    near_jamb = (jamb_d < FRAME_M)[None, :] & (y_wall < hs.door_height + FRAME_M)
    img[near_jamb] = (app.frame * 0.95).astype(F32)
    base = (y_wall < BASEBOARD_M) & ~near_jamb & ~frame_col[None, :]
    img[base & wall] = (app.baseboard[None, :] * light_w[:, None]).astype(F32)[np.nonzero(base & wall)[1]]
    _shade_floor_ceiling(geo, img, floor, ceil, z_floor, z_ceil, xj, origin, fwd, right)

    # 3. Lintels / soffits over doors, then furniture, with the z-buffer.
    if len(geo.doors):
        _paint_lintels(geo, img, zbuf, r, cosa, dirs, origin, yv, h_cam, h_ceil)
    if len(geo.furn):
        _paint_furniture(geo, img, zbuf, r, cosa, dirs, origin, yv, h_cam)

    # Exposure and white balance, the camera's tilt, sensor noise.
    gain = cond.exposure * 255.0 * np.asarray(cond.white_balance)
    out = cv2.convertScaleAbs(cv2.multiply(img, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0)))
    if warp is not None:
        out = cv2.warpPerspective(out, warp, (camera.width_px, camera.height_px),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    if cond.noise_sigma > 0:  # integer Gaussian noise from OpenCV's seeded generator (fast)
        noise = np.empty(out.shape, np.int16)
        cv2.setRNGSeed(cond.noise_seed)
        cv2.randn(noise, 0.0, float(cond.noise_sigma))
        out = cv2.add(out, noise, dtype=cv2.CV_8U)
    return out


_SKY = np.array([0.70, 0.80, 0.92], dtype=F32)
_SKY_GRADIENT = np.array([0.15, 0.12, 0.06], dtype=F32)
_GROUND = np.array([0.42, 0.47, 0.38], dtype=F32)
_FRAME_MATERIAL = np.array([1, 1, 1, 0, 1, 0, 1, 0, 1, 0, 0, 0], dtype=np.float64)


def _shade_floor_ceiling(geo, img, floor, ceil, z_floor, z_ceil, xj, origin, fwd, right):
    """Floors textured in map metres by the room under them; a plain, lit ceiling."""
    xj = xj.astype(F32)[None, :]
    for mask, zz, is_floor in ((floor, z_floor, True), (ceil, z_ceil, False)):
        rows = np.nonzero(mask.any(1))[0]
        if rows.size == 0:
            continue
        sl = slice(rows[0], rows[-1] + 1)
        zr = zz[sl]
        px = F32(origin[0]) + zr * (F32(fwd[0]) + xj * F32(right[0]))
        py = F32(origin[1]) + zr * (F32(fwd[1]) + xj * F32(right[1]))
        m = mask[sl]
        rid = geo.room_at(np.stack([px[m], py[m]], -1))
        dist = zr * np.sqrt(1 + xj**2)
        dist = np.broadcast_to(dist, m.shape)[m]
        if is_floor:
            mat = geo.floor_mat[rid]
            lit = geo.light[rid].astype(F32) * (F32(0.55) + F32(0.45) / (1 + (dist / F32(6.0)) ** 2))
            img[sl][m] = mat[:, :3] * (_texture(mat, px[m], py[m]) * lit)[:, None]
        else:
            lit = geo.light[rid].astype(F32) * (F32(0.6) + F32(0.3) / (1 + (dist / F32(5.0)) ** 2))
            img[sl][m] = geo.house.appearance.ceiling.astype(F32)[None, :] * lit[:, None]


def _column_slice(ok: np.ndarray) -> slice:
    cols = np.nonzero(ok)[0]
    return slice(int(cols[0]), int(cols[-1]) + 1)


def _row_slice(yv: np.ndarray, lo: float, hi: float) -> slice:
    """Canvas rows whose ``y`` (ascending down the image) lies in ``[lo, hi]``."""
    y = yv[:, 0]
    return slice(int(np.searchsorted(y, lo, "left")), int(np.searchsorted(y, hi, "right")))


def _paint_lintels(geo, img, zbuf, r, cosa, dirs, origin, yv, h_cam, h_ceil):
    """The wall above each door (at its near face) and the soffit inside the opening."""
    hs, app = geo.house, geo.house.appearance
    faces = geo.door_faces.reshape(-1, 2, 2)
    tf, uf = _hits(origin, dirs, faces[:, 0], faces[:, 1] - faces[:, 0])
    n = len(r)
    tf, uf = tf.reshape(n, -1, 2), uf.reshape(n, -1, 2)
    door_len = np.hypot(*(geo.doors[:, 1] - geo.doors[:, 0]).T)
    door_n = np.stack([-(geo.doors[:, 1, 1] - geo.doors[:, 0, 1]), geo.doors[:, 1, 0] - geo.doors[:, 0, 0]], 1)
    door_n /= door_len[:, None]
    hd = F32(hs.door_height)
    for k in range(len(geo.doors)):
        t_k = tf[:, k]
        near = np.argmin(t_k, 1)
        r1 = t_k[np.arange(n), near]
        ok = np.isfinite(r1) & (r1 < r)
        if not ok.any():
            continue
        sl = _column_slice(ok)
        okc = ok[sl]
        r1 = r1[sl]
        r2 = t_k[sl].max(1)
        r2 = np.where(np.isfinite(r2), r2, r1 + geo.fp.wall_thickness)
        z1 = (r1 * cosa[sl]).astype(F32)[None]
        z2 = (r2 * cosa[sl]).astype(F32)[None]
        rs = _row_slice(yv, float(np.min((h_cam - h_ceil) / z1)),
                        float(max(np.max((h_cam - hd) / z1), np.max((h_cam - hd) / z2))))
        if rs.stop <= rs.start:
            continue
        yr = yv[rs]
        y1, y2 = h_cam - yr * z1, h_cam - yr * z2
        zb = zbuf[rs, sl]
        lintel = okc[None] & (y1 >= hd) & (y1 <= h_ceil) & (z1 < zb)
        soffit = okc[None] & (y1 < hd) & (y2 >= hd) & (z1 < zb)
        if not (lintel.any() or soffit.any()):
            continue
        along = uf[sl, k][np.arange(len(r1)), near[sl]] * door_len[k]
        lroom = geo.room_at(origin + np.maximum(r1 - 0.05, 0)[:, None] * dirs[sl])
        light = (0.72 + 0.28 * abs(door_n[k] @ geo.key)) * geo.light[lroom] / np.sqrt(1 + (r1 / 9.0) ** 2)
        mat = geo.wall_mat[lroom].astype(F32)
        tex = _texture(mat[None], along.astype(F32)[None], y1)
        lrgb = mat[None, :, :3] * (tex * light.astype(F32)[None])[..., None]
        frame = (lintel & (y1 < hd + FRAME_M)) | soffit  # the head of the door frame
        patch = img[rs, sl]
        patch[:] = np.where(lintel[..., None], lrgb, patch)
        patch[frame] = (app.frame * 0.9).astype(F32)
        zb[:] = np.where(lintel | soffit, z1, zb)


def _paint_furniture(geo, img, zbuf, r, cosa, dirs, origin, yv, h_cam):
    """Furniture boxes: front faces and, below the camera, their tops."""
    app = geo.house.appearance
    ef = geo.furn_edges
    tb, _ = _hits(origin, dirs, ef[:, 0], ef[:, 1] - ef[:, 0])
    n = len(r)
    tb = tb.reshape(n, -1, 4)
    en = np.stack([-(ef[:, 1, 1] - ef[:, 0, 1]), ef[:, 1, 0] - ef[:, 0, 0]], 1)
    en = (en / np.linalg.norm(en, axis=1, keepdims=True)).reshape(-1, 4, 2)
    here = geo.light[geo.room_at(origin)]
    for k in range(len(geo.furn)):
        t_k = tb[:, k]
        r_in = t_k.min(1)
        ok = np.isfinite(r_in) & (r_in < r)
        if not ok.any():
            continue
        sl = _column_slice(ok)
        t_s = t_k[sl]
        r_in = r_in[sl]
        fin = np.isfinite(t_s)
        r_out = np.where(fin.sum(1) >= 2, np.where(fin, t_s, -np.inf).max(1), r_in)
        z_in = (r_in * cosa[sl]).astype(F32)[None]
        z_out = (r_out * cosa[sl]).astype(F32)[None]
        hb = F32(geo.furn_h[k])
        rs = _row_slice(yv, float(min(np.min((h_cam - hb) / z_in), np.min((h_cam - hb) / z_out))),
                        float(np.max(h_cam / z_in)))
        if rs.stop <= rs.start:
            continue
        yr = yv[rs]
        y_in, y_out = h_cam - yr * z_in, h_cam - yr * z_out
        okc = ok[sl][None]
        front = okc & (y_in >= 0) & (y_in <= hb)
        top = okc & (y_in > hb) & (y_out <= hb) & (yr > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            z_top = np.where(top, (h_cam - hb) / yr, np.inf)
        z_hit = np.where(front, z_in, z_top)
        zb = zbuf[rs, sl]
        vis = (front | top) & (z_hit < zb)
        if not vis.any():
            continue
        e_in = np.argmin(t_s, 1)
        shade = (0.7 + 0.3 * np.abs(en[k][e_in] @ geo.key)) * here / np.sqrt(1 + (r_in / 9.0) ** 2)
        rgb = app.furniture[k].astype(F32)
        col = np.where(top[..., None], rgb * F32(1.08 * here), rgb * shade.astype(F32)[None, :, None])
        patch = img[rs, sl]
        patch[:] = np.where(vis[..., None], col, patch)
        zb[:] = np.where(vis, z_hit, zb)
