"""``python -m cf2loc_jax.floorplan check PLAN.json [--fix --out FIXED.json]``: report every
problem of a plan (:func:`cf2loc_jax.floorplan.check.find_problems`) and, with ``--fix``, write the
safely repaired plan (:func:`cf2loc_jax.floorplan.check.repair`)."""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Sequence

from cf2loc_jax.core import errors, validate
from cf2loc_jax.floorplan.check import ERROR, CheckConfig, find_problems, repair, rounded
from cf2loc_jax.floorplan.plan import Floorplan


def build_parser() -> errors.ArgumentParser:
    p = errors.ArgumentParser(prog="python -m cf2loc_jax.floorplan",
                              description="Check a floorplan JSON (docs/floorplan_schema.md) and repair it.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="list every problem of a plan; --fix repairs what is safe to repair")
    c.add_argument("plan", help="floorplan JSON")
    c.add_argument("--fix", action="store_true", help="apply the safe repairs and write --out when the result is valid")
    c.add_argument("--out", help="where --fix writes the repaired plan (atomically; may be PLAN itself)")
    c.add_argument("--min-room-area", type=float, default=CheckConfig.min_room_area_m2,
                   help="smallest room in m² (default %(default)s)")
    c.add_argument("--snap", type=float, default=CheckConfig.snap_m,
                   help="--fix moves, trims and snaps doors by at most this many metres (default %(default)s)")
    c.add_argument("--keep-small-rooms", action="store_true",
                   help="--fix keeps rooms below --min-room-area (they stay errors) instead of dropping them "
                        "from the rooms (their walls stay either way)")
    return p


def check_file(path: str, fix: bool = False, out: str | None = None, cfg: CheckConfig = CheckConfig()) -> int:
    """Report (and with ``fix`` repair) one plan; return the exit code (0 valid, 2 not)."""
    if fix and not out:
        raise errors.InputError("--fix needs --out FIXED.json")
    if out and not fix:
        raise errors.InputError("--out is only written with --fix")
    if out:
        validate.output_file(out, "--out")  # a folder, under a file, unwritable (/proc): before any work
    fp = Floorplan.from_json(path, validate=False)
    changes: list[str] = []
    if fix:
        fp, changes = repair(fp, cfg)
        fp = rounded(fp)
    found = find_problems(fp, cfg)
    n_err = sum(f.severity == ERROR for f in found)
    # A plan the repairs cannot make valid is not written: its repairs are what they would do.
    done = "fixed" if not n_err else "would fix (not written)"
    for c in changes:
        print(f"{path}: {done}: {c}")
    for f in found:
        print(f.line(out if fix else path), file=sys.stderr)
    n_warn = len(found) - n_err
    warn = f", {n_warn} warning{'s' * (n_warn != 1)}" if n_warn else ""
    if n_err:
        what = "after the repairs" if fix else ""
        print(f"{path}: {n_err} error{'s' * (n_err != 1)}{warn} {what}".rstrip()
              + ("; nothing written, the plan is unchanged" if fix else ""))
        return errors.EXIT_BAD_INPUT
    if fix:
        folder = os.path.dirname(os.path.abspath(out))
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:
            raise errors.InputError(f"cannot create the folder ({e.strerror})", folder) from None
        try:
            fp.to_json(out)
        except OSError as e:
            raise errors.InputError(f"--out: cannot write the repaired plan ({e.strerror or e})", out) from None
        print(f"{path}: valid{warn}; wrote {out} ({len(changes)} change{'s' * (len(changes) != 1)})")
    else:
        print(f"{path}: valid{warn}")
    return 0


@errors.cli
def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    cfg = dataclasses.replace(CheckConfig(), min_room_area_m2=a.min_room_area, snap_m=a.snap,
                              keep_small_rooms=a.keep_small_rooms).check()
    return check_file(a.plan, a.fix, a.out, cfg)
