"""``python -m cf2loc_jax.evaluate``: evaluate a run (or the ray-matching baselines) on a split (:func:`cf2loc_jax.evaluation.evaluate.main`)."""

from cf2loc_jax.evaluation.evaluate import main

if __name__ == "__main__":
    main()
