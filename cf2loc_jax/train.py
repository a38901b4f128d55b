"""``python -m cf2loc_jax.train``: train stage 1 or the stage-2 refiner from a config file (:func:`cf2loc_jax.training.train.main`)."""

from cf2loc_jax.training.train import main

if __name__ == "__main__":
    main()
