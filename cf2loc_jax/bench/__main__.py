"""``python -m cf2loc_jax.bench [--quick] [--only AREA ...] [--out DIR]``."""

from __future__ import annotations

import datetime
import importlib
import json
import os
import traceback

from cf2loc_jax import bench
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli


def _module(area: str):
    """``cf2loc_jax.bench.AREA``, or None if there is no such module."""
    try:
        return importlib.import_module(f"cf2loc_jax.bench.{area}")
    except ModuleNotFoundError as e:
        if e.name == f"cf2loc_jax.bench.{area}":
            return None
        raise


def _get(tree: dict, path: str):
    for key in path.split("/"):
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _headline(results: dict) -> list[str]:
    """The summary table: each area module's ``HEADLINE`` rows ``(what, path, unit, target)``."""
    rows = [(area, what, _get(results["areas"][area], path), unit, target)
            for area in bench.AREAS if area in results["areas"]
            for what, path, unit, target in getattr(_module(area), "HEADLINE", ())]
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
        module = _module(area)
        if module is None:
            print(f"[bench] {area}: no benchmark module yet, skipped")
            continue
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
