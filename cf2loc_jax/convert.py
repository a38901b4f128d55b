"""``python -m cf2loc_jax.convert``: import the official PyTorch checkpoints and datasets (:func:`cf2loc_jax.weights.convert.main`)."""

from cf2loc_jax.weights.convert import main

if __name__ == "__main__":
    main()
