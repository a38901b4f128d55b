"""Photos from other cameras, measured with the renderer (issue 30; docs/cameras.md).

``python -m cf2loc_jax.studies.cameras --checkpoint runs/qs_vit1750/refiner --out runs/cameras``

The test poses of a synthetic run's test houses are rendered again (each view's own camera height,
light, noise and tilt jitter, from the scene's ``scene.json``) by other cameras: horizontal fields
of view, aspects, an added pitch or roll, and a JPEG stored turned with an EXIF orientation. Each
photo is localized twice by both stages: **converted** (``localize``'s conversion told the true
camera: :class:`cf2loc_jax.localization.localize.PhotoConverter`) and **plain** (resized to the
model's input, as before the conversion existed; the rotated JPEG read as stored). The model's
own camera is the yardstick. Recall at 1 m and at 1 m + 30 deg (``<=``, the official convention)
with 95 % Wilson intervals; every query draws the key of its frame, so the rows are paired.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import tempfile
import time

import jax
import numpy as np
from PIL import Image
from tqdm import tqdm

from cf2loc_jax.core import runtime, sharding, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.data.camera import Intrinsics, ModelCamera, read_camera
from cf2loc_jax.data.layouts import Photo, read_rgb
from cf2loc_jax.data.transforms import (
    floorplan_input,
    floorplan_source,
    prepare_image,
    refiner_crop,
    refiner_source,
)
from cf2loc_jax.evaluation import metrics
from cf2loc_jax.evaluation.evaluate import localize_fn, refine_fn
from cf2loc_jax.localization import camera
from cf2loc_jax.localization.inference import SamplerConfig, load_run, query_keys
from cf2loc_jax.localization.localize import PhotoConverter
from cf2loc_jax.models import experiment
from cf2loc_jax.synthetic import render
from cf2loc_jax.synthetic.houses import House

JPEG_QUALITY = 95
EXIF_ROTATED = 6  # stored turned 90 deg counter-clockwise: shown after turning it clockwise
THRESHOLD_M, THRESHOLD_DEG = metrics.JOINT_THRESHOLD
MODES = ("converted", "plain")


@dataclasses.dataclass(frozen=True)
class Condition:
    """One way of taking the test photos: the camera (``width_px`` x ``height_px``, ``hfov_deg``),
    the tilt added to each view's own (degrees), and the EXIF orientation it is stored with."""

    name: str
    width_px: int
    height_px: int
    hfov_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    exif_orientation: int = 1


def conditions(model: ModelCamera) -> list[Condition]:
    """The model's own camera first, then the issue's list. The aspects keep the model's width and its
    field of view across the long side (3:4 is the 4:3 camera held upright: its hfov is the 4:3 vfov)."""
    k = model.intrinsics
    w, h, fov = k.width_px, k.height_px, round(k.hfov_deg, 6)
    portrait = math.degrees(2 * math.atan(math.tan(math.radians(fov) / 2) * 3 / 4))
    return [
        Condition("own camera", w, h, fov),
        *[Condition(f"hfov {f:g} deg", w, h, f) for f in (60.0, 70.0, 90.0, 100.0)],
        Condition("16:9", w, round(w * 9 / 16), fov),
        Condition("4:3", w, round(w * 3 / 4), fov),
        Condition(f"3:4 (hfov {portrait:.1f})", round(w * 3 / 4), w, portrait),
        *[Condition(f"pitch {p:+g} deg", w, h, fov, pitch_deg=p) for p in (10.0, -10.0)],
        *[Condition(f"roll {r:+g} deg", w, h, fov, roll_deg=r) for r in (5.0, -5.0)],
        Condition("JPEG, EXIF orientation 6", w, h, fov, exif_orientation=EXIF_ROTATED),
    ]


def stored_for_orientation(rgb: np.ndarray, orientation: int) -> np.ndarray:
    """The pixels a camera stores for an upright ``rgb`` under EXIF ``orientation`` (1 or 6)."""
    return {1: rgb, 6: np.rot90(rgb, 1)}[orientation]


def exif_orientation_bytes(orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif.tobytes()


class Queries:
    """The test queries ``(scene, frame)`` and what rendering and localizing them needs."""

    def __init__(self, config, refiner_data, views_per_scene: int, max_scenes: int):
        self.ds = ds = experiment.open_split(config, config.dataset.test_split, progress=False)
        self.data = experiment.data_config(config)
        self.refiner_data = refiner_data
        scenes = range(len(ds.scenes) if max_scenes <= 0 else min(max_scenes, len(ds.scenes)))
        self.items = [(s, f) for s in scenes for f in range(min(views_per_scene, len(ds.scenes[s].poses)))]
        self._houses: dict[int, tuple[render.SceneGeometry, list]] = {}
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def maps(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Scene ``s``'s stage-1 floorplan input and the map the refiner's crops are cut from."""
        if s not in self._maps:
            rep = self.data.floorplan_representation
            self._maps[s] = (floorplan_input(floorplan_source(self.ds, s, rep), self.data.floorplan_size, rep),
                             refiner_source(self.ds, s, self.refiner_data.refiner_representation))
        return self._maps[s]

    def render(self, s: int, f: int, c: Condition) -> np.ndarray:
        """View ``f`` of scene ``s`` (its own conditions, from ``scene.json``) by condition ``c``'s camera."""
        if s not in self._houses:
            with open(os.path.join(self.ds.scenes[s].dir, "scene.json")) as fh:
                d = json.load(fh)
            views = [render.ViewConditions(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()})
                     for c in d["views"]]
            self._houses[s] = (render.SceneGeometry(House.from_dict(d)), views)
        geo, views = self._houses[s]
        v = views[f]
        tilt = dataclasses.replace(v, pitch=v.pitch + math.radians(c.pitch_deg), roll=v.roll + math.radians(c.roll_deg))
        return render.render_view(geo, self.ds.scenes[s].poses[f], render.Camera(c.height_px, c.width_px, c.hfov_deg),
                                  tilt).rgb


def model_inputs(rgb: np.ndarray, c: Condition, model: ModelCamera, data, folder: str) -> dict[str, np.ndarray]:
    """``{"converted": ..., "plain": ...}`` model inputs of one rendered photo under condition ``c``:
    told the true camera, or resized as before (a rotated JPEG read as stored)."""
    convert = PhotoConverter(model, data, camera.UserCamera(hfov_deg=c.hfov_deg, pitch_deg=c.pitch_deg,
                                                            roll_deg=c.roll_deg))
    if c.exif_orientation == 1:
        return {"converted": convert.convert(Photo(rgb, 1, None, ())).image, "plain": prepare_image(rgb, data)}
    path = os.path.join(folder, "photo.jpg")
    Image.fromarray(np.ascontiguousarray(stored_for_orientation(rgb, c.exif_orientation))).save(
        path, "JPEG", quality=JPEG_QUALITY, exif=exif_orientation_bytes(c.exif_orientation))
    return {"converted": convert(path).image, "plain": prepare_image(read_rgb(path), data)}


def recall_row(final: np.ndarray, poses: np.ndarray, res: np.ndarray) -> dict:
    """Recall at 1 m and at 1 m + 30 deg (``<=``) with their 95 % Wilson intervals."""
    xy, th = metrics.pose_errors(final, poses, res)
    n = len(xy)
    r1 = 100.0 * float(np.mean(xy <= THRESHOLD_M))
    r30 = 100.0 * float(np.mean((xy <= THRESHOLD_M) & (th <= THRESHOLD_DEG)))
    return {"n": n, "recall_1m": r1, "recall_1m_ci": metrics.wilson_interval(r1, n),
            "recall_1m_30deg": r30, "recall_1m_30deg_ci": metrics.wilson_interval(r30, n)}


def measure(run_dir: str, views_per_scene: int, max_scenes: int, batch: int, seed: int) -> dict:
    """Per condition: render the queries' photos, localize both versions, their recalls."""
    run = load_run(run_dir)
    if not run.two_stage:
        raise InputError("the study measures the two-stage pose: give a refiner run", run_dir)
    model = read_camera(run_dir, run.config)
    refiner_data = experiment.data_config(run.refiner_config)
    q = Queries(run.config, refiner_data, views_per_scene, max_scenes)
    mesh = sharding.make_mesh(1)
    stage1 = localize_fn(run.stage1, SamplerConfig.from_config(run.config), mesh)
    fine_fn = refine_fn(run.refiner, mesh)
    poses = np.stack([q.ds.scenes[s].poses[f] for s, f in q.items])
    res = np.array([q.ds.scenes[s].resolution for s, _ in q.items], np.float32)
    wh = np.array([q.ds.scenes[s].map_wh for s, _ in q.items], np.float32)
    plans = np.stack([q.maps(s)[0] for s, _ in q.items])
    keys = query_keys(seed, np.arange(len(q.items)))  # query i draws key i in every condition: paired rows
    rows, render_s, localize_s = [], 0.0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for c in tqdm(conditions(model), desc="conditions", unit="condition", file=sys.stderr):
            t0 = time.perf_counter()
            made = [model_inputs(q.render(s, f, c), c, model, q.data, tmp) for s, f in q.items]
            t1 = time.perf_counter()
            for mode in MODES:
                finals = []
                for lo in range(0, len(q.items), batch):
                    idx = np.arange(lo, min(lo + batch, len(q.items)))
                    rows_ = np.concatenate([idx, np.full(batch - len(idx), idx[-1])])  # one compiled shape
                    img = np.stack([made[j][mode] for j in rows_])
                    out = jax.device_get(stage1(run.stage1_vars, img, plans[rows_], wh[rows_], res[rows_], keys[rows_]))
                    local = np.stack([np.stack([refiner_crop(q.maps(q.items[j][0])[1], cand, float(res[j]), refiner_data)
                                                for cand in out.modes[r]]) for r, j in enumerate(rows_)])
                    fine = jax.device_get(fine_fn(run.refiner_vars, img, local, out.modes, out.mode_valid, wh[rows_],
                                                  res[rows_], out.image_tokens))
                    finals.append(np.asarray(fine.pose)[:len(idx)])
                share = None
                if mode == "converted":
                    k = Intrinsics.from_hfov(c.width_px, c.height_px, c.hfov_deg)
                    cv = camera.conversion(k, model, q.data.image_size, camera.UserCamera(pitch_deg=c.pitch_deg,
                                                                                           roll_deg=c.roll_deg))
                    share = {"padded": cv.padded, "cropped": cv.cropped}
                rows.append({"condition": c.name, "mode": mode, **recall_row(np.concatenate(finals), poses, res),
                             "conversion": share, "camera": dataclasses.asdict(c)})
            render_s += t1 - t0
            localize_s += time.perf_counter() - t1
    return {"run": run_dir, "queries": len(q.items), "scenes": len({s for s, _ in q.items}),
            "views_per_scene": views_per_scene, "seed": seed, "render_s": render_s,
            "localize_s": localize_s, "model_camera": json.loads(model.to_json()), "rows": rows}


def _cell(r: dict, key: str) -> str:
    lo, hi = r[f"{key}_ci"]
    return f"{r[key]:.1f} ({lo:.1f}-{hi:.1f})"


def table(result: dict) -> str:
    """The markdown table: one row per condition, converted and plain side by side."""
    by = {(r["condition"], r["mode"]): r for r in result["rows"]}
    lines = [("| photos | converted: 1 m | converted: 1 m + 30° | plain resize: 1 m | plain resize: 1 m + 30° | "
              "padded / cropped |"), "|---|---|---|---|---|---|"]
    for name in dict.fromkeys(r["condition"] for r in result["rows"]):
        plain, conv = by[(name, "plain")], by[(name, "converted")]
        c = conv["conversion"]
        lines.append(f"| {name} | {_cell(conv, 'recall_1m')} | {_cell(conv, 'recall_1m_30deg')} | "
                     f"{_cell(plain, 'recall_1m')} | {_cell(plain, 'recall_1m_30deg')} | "
                     f"{100 * c['padded']:.0f} % / {100 * c['cropped']:.0f} % |")
    return "\n".join(lines) + "\n"


@cli
def main(argv: list[str] | None = None) -> None:
    p = ArgumentParser(prog="cf2loc_jax.studies.cameras", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="runs/qs_vit1750/refiner", help="a two-stage run on a synthetic dataset")
    p.add_argument("--out", default="runs/cameras", help="folder for cameras.json and cameras.md")
    p.add_argument("--views-per-scene", type=int, default=2, help="the first N test views of each test house")
    p.add_argument("--scenes", type=int, default=0, help="the first N test houses (0: all)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    runtime.configure_cli()
    validate.at_least(args.views_per_scene, 1, "--views-per-scene")
    validate.at_least(args.batch, 1, "--batch")
    validate.output_dir(args.out, "--out")
    result = measure(args.checkpoint, args.views_per_scene, args.scenes, args.batch, args.seed)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "cameras.json"), "w") as f:
        json.dump(result, f, indent=1)
    md = table(result)
    with open(os.path.join(args.out, "cameras.md"), "w") as f:
        f.write(md)
    print(md)


if __name__ == "__main__":
    main()
