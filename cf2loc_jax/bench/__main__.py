"""``python -m cf2loc_jax.bench [--quick] [--only AREA ...] [--out DIR]``."""

from __future__ import annotations

import datetime
import importlib
import json
import os
import traceback

from cf2loc_jax import bench
from cf2loc_jax.errors import ArgumentParser, InputError, cli


def _get(tree: dict, path: str):
    for key in path.split("/"):
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


# (area, what, path to the number in that area's results, unit, target)
HEADLINE = (
    ("synthetic", "generator at 360x640, all cores", "full_size_all_cores/images_per_s_median", "images/s", ">= 20"),
    ("synthetic", "generator at the quickstart size", "quickstart_size_all_cores/images_per_s_median", "images/s", ""),
    ("data", "stage-1 loader, batch 8, 360x640, 2 workers", "results/stage1_2_workers/samples_per_s", "samples/s", ""),
    ("data", "official-size training step (s3d.py, batch 8)", "results/training_step/samples_per_s", "samples/s", ""),
    ("data", "loader / training step", "results/loader_vs_training", "x", "well above 1"),
    ("kde", "top-k pick, 64 particles", "results/top_k_batch1_median_ms", "ms", ""),
    ("kde", "mean-shift + NMS, 64 particles", "results/mean_shift_batch1_median_ms", "ms", ""),
    ("stage1", "backbone, ours (official-size)", "results/official_size/pieces/backbone/median_ms", "ms", ""),
    ("stage1", "backbone, official PyTorch", "results/official_size/official/backbone/median_ms", "ms", ""),
    ("stage1", "map encoder, ours", "results/official_size/pieces/map_encoder/median_ms", "ms", ""),
    ("stage1", "map encoder, official PyTorch", "results/official_size/official/map_encoder/median_ms", "ms", ""),
    ("stage1", "10-step sampler, ours", "results/official_size/pieces/sampler/median_ms", "ms", ""),
    ("stage1", "10-step sampler, official PyTorch", "results/official_size/official/sampler/median_ms", "ms", ""),
    ("stage1", "sampler ours / official", "results/targets/sampler_vs_official/value", "x", "<= 0.333"),
    ("stage1", "end to end, ours", "results/official_size/pieces/end_to_end/median_ms", "ms", ""),
    ("stage1", "end to end, official PyTorch", "results/official_size/official/end_to_end/median_ms", "ms", ""),
    ("stage1", "FLOP bound (84 GFLOP at the measured matmul rate)", "results/official_size/flop_bound_ms", "ms", ""),
    ("stage1", "end to end / FLOP bound", "results/targets/end_to_end_vs_flop_bound/value", "x", "<= 1.3"),
    ("stage1", "end to end, synthetic config", "results/synthetic/pieces/end_to_end/median_ms", "ms", ""),
)


def _headline(results: dict) -> list[str]:
    rows = [(area, what, _get(results["areas"].get(area, {}), path), unit, target)
            for area, what, path, unit, target in HEADLINE]
    rows = [r for r in rows if isinstance(r[2], (int, float))]
    if not rows:
        return []
    lines = ["## Summary (medians)", "", "| area | what | value | target |", "|---|---|---:|---|"]
    lines += [f"| {a} | {w} | {v:g} {u} | {t} |" for a, w, v, u, t in rows]
    return lines + ["", "Full results per area below (and in `results.json`).", ""]


def _markdown(results: dict) -> str:
    lines = ["# Benchmark results", "", f"Measured {results['date']} (`bin/bench{' --quick' if results['quick'] else ''}`).", ""]
    lines += ["## Machine", ""] + [f"- {k}: {v}" for k, v in results["machine"].items()] + [""]
    lines += _headline(results)
    for area, res in results["areas"].items():
        lines += [f"## {area}", "", "```json", json.dumps(res, indent=2, sort_keys=True), "```", ""]
    return "\n".join(lines)


@cli
def main(argv: list[str] | None = None) -> None:
    p = ArgumentParser(prog="cf2loc_jax.bench", description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer repeats and smaller sizes")
    p.add_argument("--only", nargs="+", choices=bench.AREAS, help="run only these areas")
    p.add_argument("--out", default="benchmarks", help="folder for results.json and RESULTS.md")
    args = p.parse_args(argv)
    areas = args.only or bench.AREAS
    out_json = os.path.join(args.out, "results.json")
    results = {"areas": {}}
    if os.path.exists(out_json) and args.only:  # keep the other areas' numbers
        with open(out_json) as f:
            results = json.load(f)
    results.update(date=datetime.datetime.now().isoformat(timespec="seconds"), quick=args.quick, machine=bench.machine())
    for area in areas:
        try:
            module = importlib.import_module(f"cf2loc_jax.bench.{area}")
        except ModuleNotFoundError as e:
            if e.name == f"cf2loc_jax.bench.{area}":
                print(f"[bench] {area}: no benchmark module yet, skipped")
                continue
            raise
        print(f"[bench] {area} ...", flush=True)
        try:
            results["areas"][area] = module.run(quick=args.quick)
        except InputError:
            raise
        except Exception:  # one broken area must not lose the others' numbers
            results["areas"][area] = {"error": traceback.format_exc(limit=3)}
        print(json.dumps(results["areas"][area], indent=2, sort_keys=True))
    os.makedirs(args.out, exist_ok=True)
    tmp = out_json + ".tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=2, sort_keys=True)
    os.replace(tmp, out_json)
    with open(os.path.join(args.out, "RESULTS.md"), "w") as f:
        f.write(_markdown(results))
    print(f"[bench] wrote {out_json} and RESULTS.md")


if __name__ == "__main__":
    main()
