"""``python -m cf2loc_jax.evaluate``: evaluate a run (or the ray-matching baselines) on a split
(:func:`cf2loc_jax.evaluation.evaluate.main`); with ``--sequences ROOT``, sequential localization
on a split's camera walks (:func:`cf2loc_jax.tracking.evaluate.main`)."""

import sys

from cf2loc_jax.core.errors import cli
from cf2loc_jax.evaluation.evaluate import main as evaluate_frames
from cf2loc_jax.tracking.evaluate import main as evaluate_sequences


@cli  # the outermost wrapper: it reports an interrupt or bad input of either command and ends the process
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    sequences = any(a == "--sequences" or a.startswith("--sequences=") for a in argv)
    (evaluate_sequences if sequences else evaluate_frames)(argv)


if __name__ == "__main__":
    main()
