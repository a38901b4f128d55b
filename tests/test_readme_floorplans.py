"""The worked example of docs/usage.md ("Your own floorplans", linked from the README) runs as written,
at tiny sizes, so it stays true."""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys

import cv2
import pytest

from cf2loc_jax.floorplan import plan as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "usage.md")
SECTION = "## Your own floorplans"
# Documented value -> tiny test value; each must appear in the section (so the sizes stay in step).
TINY = {"--image-size 360 640": "--image-size 32 48", "--views-per-scene 20": "--views-per-scene 2"}


def readme_commands() -> list[tuple[list[str], int]]:
    """``(argv, expected exit code)`` of every ``python -m cf2loc_jax...`` line of the section,
    continuations joined; a comment saying ``exit 2`` expects 2."""
    text = open(DOC, encoding="utf-8").read()
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    section = text[start:end if end > 0 else None]
    for key in TINY:
        assert key in section, key
    blocks = re.findall(r"```bash\n(.*?)```", section, re.S)
    commands = []
    for line in "\n".join(blocks).replace("\\\n", " ").splitlines():
        cmd, _, comment = line.partition("#")
        if not cmd.strip().startswith("python -m cf2loc_jax."):
            continue
        for key, value in TINY.items():
            cmd = cmd.replace(key, value)
        commands.append((shlex.split(cmd), 2 if "exit 2" in comment else 0))
    return commands


def test_readme_section_has_the_worked_example():
    names = [argv[2] for argv, _ in readme_commands()]
    assert names == ["cf2loc_jax.floorplan", "cf2loc_jax.floorplan", "cf2loc_jax.localize", "cf2loc_jax.synthetic",
                     "cf2loc_jax.data.check", "cf2loc_jax.evaluate"]


@pytest.mark.slow
def test_readme_worked_example_runs(trained_run, tiny_dataset, tmp_path):
    run, _, _ = trained_run
    shutil.copytree(os.path.join(ROOT, "examples"), tmp_path / "examples")
    photo = cv2.imread(str(tiny_dataset / "scene_00000" / "imgs" / "000.png"))
    cv2.imwrite(str(tmp_path / "my_photo.jpg"), photo)
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    outputs = []
    for argv, expected in readme_commands():
        argv = [sys.executable if a == "python" else str(run) if a == "runs/quickstart/run" else a for a in argv]
        r = subprocess.run(argv + (["--no-progress"] if argv[2] in ("cf2loc_jax.synthetic", "cf2loc_jax.evaluate")
                                   else []), cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == expected, (argv, r.stdout[-2000:], r.stderr[-2000:])
        assert "Traceback" not in r.stderr
        outputs.append(r)
    # check: every problem listed; --fix: a valid plan written; localize: a pose in the plan's pixels.
    assert outputs[0].stderr.count("\n") >= 5 and "[end-overhang" in outputs[0].stderr
    fixed = F.Floorplan.from_json(tmp_path / "my_plans" / "flat.json")
    result = json.loads(outputs[2].stdout)
    assert 0 <= result["pose"]["x_px"] <= fixed.width_px and "hypotheses" in result
    # The dataset: one scene per plan, all in test, clean; the evaluation counts the rooms.
    data = tmp_path / "data" / "my_plans"
    assert sorted(p for p in os.listdir(data) if p.startswith("scene_")) == ["scene_00000", "scene_00001"]
    assert "clean" in outputs[4].stdout
    summary = json.loads(next((tmp_path / "runs").rglob("summary.json")).read_text())
    assert summary["chance"]["free_space"] == f"{F.FREE_SPACE_ROOMS} (2 scenes)"
    assert summary["stage1"]["count"] == 4
