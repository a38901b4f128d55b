"""Multi-process (multi-host) runs on JAX's own distributed runtime.

``--multihost`` calls ``jax.distributed.initialize`` before anything else touches JAX. With no
further flag JAX finds the cluster itself (SLURM: ``srun``; Open MPI: ``mpirun``; the others JAX
detects); ``--coordinator HOST:PORT --num-processes N --process-id I`` name it explicitly (any
launcher, or several processes on one machine). After that ``jax.devices()`` lists every
process's devices, so :func:`cf2loc_jax.sharding.make_mesh` spans them all; each process feeds
its own rows of every global batch; only the primary process (index 0) writes files that are not
checkpoints (config, metrics, pictures). CPU processes talk through gloo collectives.
"""

from __future__ import annotations

import argparse
import re

import jax

from cf2loc_jax.errors import InputError

CPU_COLLECTIVES = "gloo"
_ADDRESS = re.compile(r"^\[?[A-Za-z0-9_.:-]+\]?:\d{1,5}$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The multi-host flags (shared by the CLIs that can run over several processes)."""
    g = parser.add_argument_group("multi-host")
    g.add_argument("--multihost", action="store_true",
                   help="join a multi-process run (cluster detected by JAX: SLURM, Open MPI, ...)")
    g.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (implies --multihost)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes (with --coordinator)")
    g.add_argument("--process-id", type=int, default=None, help="this process's index (with --coordinator)")


def requested(args: argparse.Namespace) -> bool:
    return bool(args.multihost or args.coordinator or args.num_processes is not None or args.process_id is not None)


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse inconsistent multi-host flags with one line."""
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        raise InputError("--coordinator, --num-processes and --process-id go together (or none: cluster detection)")
    if args.coordinator is None:
        return
    if not _ADDRESS.match(args.coordinator):
        raise InputError(f"--coordinator must be HOST:PORT, got {args.coordinator!r}")
    if args.num_processes < 1:
        raise InputError(f"--num-processes must be at least 1, got {args.num_processes}")
    if not 0 <= args.process_id < args.num_processes:
        raise InputError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")


def initialize(args: argparse.Namespace) -> bool:
    """``jax.distributed.initialize`` as the flags ask (before any JAX computation); returns
    whether it ran. A cluster that cannot be found or joined is one line, not a traceback."""
    if not requested(args):
        return False
    check_arguments(args)
    if "jax_cpu_collectives_implementation" in jax.config.values:
        jax.config.update("jax_cpu_collectives_implementation", CPU_COLLECTIVES)
    try:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (ValueError, RuntimeError) as e:  # no cluster detected / coordinator unreachable
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"cannot start the multi-host runtime: {first}")
    return True


def is_primary() -> bool:
    """Whether this process writes the run's non-checkpoint files (process 0)."""
    return jax.process_index() == 0
