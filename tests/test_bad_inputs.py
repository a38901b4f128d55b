"""Every CLI against the bad-input corpus of tests/badinputs.py, in-process: one line naming the
file or flag, exit 2, no traceback, and nothing that was already on disk changed."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cf2loc_jax import localize
from cf2loc_jax.evaluation import evaluate
from cf2loc_jax.training import train
from cf2loc_jax.weights import convert
from cf2loc_jax.data import check, prepare_zind
from cf2loc_jax.data.layouts import read_map_file, read_rgb
from cf2loc_jax.synthetic import __main__ as synthetic
from tests import badinputs

MAINS = {"localize": localize.main, "evaluate": evaluate.main, "train": train.main, "check": check.main,
         "synthetic": synthetic.main, "prepare_zind": prepare_zind.main, "convert": convert.main}
ALLOWED_WARNINGS = ("warning: no --partition given",)


def _tree_hashes(*roots: Path) -> dict[str, str]:
    out = {}
    for root in roots:
        for d, _, names in os.walk(root):
            for n in names:
                p = os.path.join(d, n)
                with open(p, "rb") as f:
                    out[p] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, tiny_dataset, trained_run):
    from tests.test_convert import KEYS, official_config, write_yaml

    d = tmp_path_factory.mktemp("badinputs")
    run = trained_run[0]
    cases = badinputs.make_corpus(d, tiny_dataset, run)
    official = write_yaml(d / "official.yaml", official_config(KEYS["stage1_s3d_config"]))
    cases = [badinputs.Case(c.name, c.cli, [str(official) if a == "OFFICIAL" else a for a in c.argv], c.needle)
             for c in cases]
    return d, run, cases


def test_every_cli_refuses_the_corpus_with_one_line(corpus, tiny_dataset, capsys):
    d, run, cases = corpus
    assert len(cases) >= 60 and {c.cli for c in cases} == set(MAINS)
    failures = []
    for case in cases:
        before = _tree_hashes(d, tiny_dataset, run)
        with pytest.raises(SystemExit) as e:
            MAINS[case.cli](case.argv)
        captured = capsys.readouterr()
        lines = [x for x in captured.err.strip().splitlines() if not x.startswith(ALLOWED_WARNINGS)]
        ok = (e.value.code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and case.needle in lines[0]
              and "Traceback" not in captured.err)
        if not ok:
            failures.append((case.name, e.value.code, captured.err.strip()[-400:]))
        after = _tree_hashes(d, tiny_dataset, run)
        changed = sorted(p for p, h in before.items() if after.get(p) != h)  # new files may appear (a new workdir)
        if changed:
            failures.append((case.name, "changed or deleted", changed[:3]))
    assert not (d / "pwned").exists()
    assert not failures, "\n".join(map(str, failures))


def test_16_bit_and_transparent_images_are_scaled_and_composited(tmp_path):
    """Accepted, but read right: 16-bit levels scaled (not clipped to white), transparency = white."""
    import cv2

    gray16 = np.full((20, 30), 20000, np.uint16)
    gray16[5] = 0
    cv2.imwrite(str(tmp_path / "map16.png"), gray16)
    m = read_map_file(tmp_path / "map16.png")
    assert m.dtype == np.uint8 and m[0, 0] == round(20000 * 255 / 65535) and m[5, 0] == 0  # walls kept
    photo16 = np.full((20, 30, 3), 40000, np.uint16)
    cv2.imwrite(str(tmp_path / "photo16.png"), photo16)
    assert abs(int(read_rgb(tmp_path / "photo16.png")[0, 0, 0]) - round(40000 * 255 / 65535)) <= 1
    cv2.imwrite(str(tmp_path / "gray16photo.png"), gray16)
    assert read_rgb(tmp_path / "gray16photo.png")[0, 0, 0] == 78  # not 255 (clipped)
    rgba = np.zeros((20, 30, 4), np.uint8)  # black walls on a transparent background
    rgba[5, :, 3] = 255
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    m = read_map_file(tmp_path / "rgba.png")
    assert (m[0] == 255).all() and (m[5] == 0).all()


def test_damaged_checkpoints_exit_2_without_shutdown_tracebacks(corpus):
    """In a fresh process (where orbax's and tensorstore's threads outlive the error): steps with
    no integrity record and truncated array data reach orbax itself, which fails; the user sees
    one line, and no traceback at interpreter shutdown."""
    import shutil
    import subprocess
    import sys

    d, run, _ = corpus
    bad = d / "unsealed_damaged_run"
    shutil.copytree(run, bad)
    for record in bad.glob("checkpoints/*/*/cf2loc_integrity.json"):
        record.unlink()
    for data in bad.glob("checkpoints/*/*/model/**/d/*"):
        with open(data, "r+b") as f:
            f.truncate(8)
    r = subprocess.run([sys.executable, "-m", "cf2loc_jax.evaluate", "--checkpoint", str(bad), "--no-progress"],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("WARNING:absl")]
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert "no intact checkpoint" in lines[0] and "orbax cannot restore it" in lines[0]
    assert "Traceback" not in r.stderr and "Event loop is closed" not in r.stderr


def test_picture_leaves_out_poses_off_the_map():
    """A pose far outside the map (or not finite) draws nothing rather than overflowing OpenCV."""
    from cf2loc_jax.evaluation import viz

    base = np.full((40, 60), 255, np.uint8)
    plain = viz.draw_localization(base, 0.02)
    far = viz.draw_localization(base, 0.02, pose=np.array([1e9, 1e9, 0.0]), true_pose=np.array([np.nan, 3.0, 0.0]))
    assert np.array_equal(far, plain)
    near = viz.draw_localization(base, 0.02, pose=np.array([30.0, 20.0, 0.0]))
    assert not np.array_equal(near, plain)
