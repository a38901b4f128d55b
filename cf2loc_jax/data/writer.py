"""Write scenes and split files in any dataset layout, atomically.

The inverse of :mod:`cf2loc_jax.data.layouts`: poses given in the internal convention are
stored in the layout's units, origin and theta sign, so reading the scene back gives the same
poses. A scene is written into a hidden temporary folder next to its destination and renamed
into place when complete, so an interrupted writer never leaves a scene that looks complete.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import yaml
from PIL import Image

from cf2loc_jax.data.layouts import Layout, get_layout
from cf2loc_jax.floorplan.geometry import write_text_atomic

VIEWS_PER_PANORAMA = 4  # official ZInD prepare: yaw 0/90/180/270 -> "<pano>-<view>.jpg"


def default_image_names(layout: Layout, n: int) -> list[str]:
    """File names the public tools use: ``000.png`` (S3D), ``00000.png`` (Gibson),
    ``00000-0.jpg`` (ZInD), ``0.png`` (SemRayLoc)."""
    if layout.name == "s3d":
        return [f"{i:03d}.png" for i in range(n)]
    if layout.name == "gibson":
        return [f"{i:05d}.png" for i in range(n)]
    if layout.name == "zind":
        return [f"{i // VIEWS_PER_PANORAMA:05d}-{i % VIEWS_PER_PANORAMA}.jpg" for i in range(n)]
    return [f"{i}.png" for i in range(n)]


def _rows(values: np.ndarray) -> str:
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.asarray(values))


def _save_image(path: Path, array: np.ndarray) -> None:
    img = Image.fromarray(np.ascontiguousarray(array))
    if path.suffix.lower() in (".jpg", ".jpeg"):
        img.save(path, quality=95)
    else:
        img.save(path)


def write_scene(
    root: str | os.PathLike,
    name: str,
    layout: str | Layout,
    images: Sequence[np.ndarray],
    poses: np.ndarray,
    depth: np.ndarray,
    map_gray: np.ndarray | None,
    semantic: np.ndarray | None = None,
    semantic_rays: np.ndarray | None = None,
    resolution: float | None = None,
    image_names: Sequence[str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write one scene folder ``root/name`` in ``layout``; returns its path.

    ``images``: uint8 RGB ``[H, W, 3]`` each; ``poses``: ``[N, 3]`` internal ``(x_px, y_px,
    theta)``; ``depth``: ``[N, D]`` metres (written as given); ``map_gray``: uint8 ``[H, W]``
    (``map.png``; unused by ``semrayloc``, whose map is the semantic one); ``semantic``: uint8
    RGB colour map of the same size (required by ``semrayloc``, optional for ``s3d``/``zind``);
    ``semantic_rays``: ``[N, D]`` floorplan label ids of the ray hits (required by ``semrayloc``,
    optional for ``s3d``; stored in the layout's codes).
    """
    spec = layout if isinstance(layout, Layout) else get_layout(layout)
    res = float(resolution if resolution is not None else spec.resolution)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    depth = np.asarray(depth, dtype=np.float64)
    n = len(images)
    if not (len(poses) == len(depth) == n):
        raise ValueError(f"counts differ: {n} images, {len(poses)} poses, {len(depth)} depth rows")
    map_is_semantic = spec.map_file == spec.semantic_map_file
    main_map = semantic if map_is_semantic else map_gray
    if main_map is None:
        raise ValueError(f"layout {spec.name} needs {'semantic' if map_is_semantic else 'map_gray'}")
    if semantic is not None and spec.semantic_map_file is None:
        raise ValueError(f"layout {spec.name} has no semantic map")
    if semantic_rays is not None and spec.semantic_ray_file is None:
        raise ValueError(f"layout {spec.name} has no semantic rays")
    if semantic_rays is None and spec.semantic_rays_required:
        raise ValueError(f"layout {spec.name} needs semantic rays")
    names = list(image_names) if image_names is not None else default_image_names(spec, n)
    h, w = main_map.shape[:2]

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / name
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists (pass overwrite=True to replace it)")
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=root))
    try:
        (tmp / spec.rgb_dir).mkdir()
        for fname, img in zip(names, images):
            _save_image(tmp / spec.rgb_dir / fname, img)
        _save_image(tmp / spec.map_file, main_map)
        if semantic is not None and spec.semantic_map_file != spec.map_file:
            _save_image(tmp / spec.semantic_map_file, semantic)
        stored = spec.poses_from_internal(poses, (w, h), res)
        if spec.name == "s3d":  # F3Loc's poses_map.txt: x y theta roll pitch
            stored = np.concatenate([stored, np.zeros((n, 2))], axis=1)
        (tmp / spec.pose_file).write_text(_rows(stored), encoding="utf-8")
        (tmp / spec.depth_file).write_text(_rows(depth), encoding="utf-8")
        if semantic_rays is not None:
            codes = spec.ray_labels_from_internal(semantic_rays)
            text = "".join(" ".join(str(int(v)) for v in row) + "\n" for row in codes)
            (tmp / spec.semantic_ray_file).write_text(text, encoding="utf-8")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def write_split(root: str | os.PathLike, splits: Mapping[str, Sequence[str]], path: str | os.PathLike | None = None) -> Path:
    """Write ``split.yaml`` (``{split: [scene, ...]}``) atomically; returns its path."""
    target = Path(path) if path is not None else Path(root) / "split.yaml"
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, yaml.safe_dump({k: list(v) for k, v in splits.items()}, sort_keys=False))
    return target
