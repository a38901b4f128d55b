"""``python -m cf2loc_jax.cache build|check``: the feature cache of a config's frozen image path (:func:`cf2loc_jax.training.cache.main`)."""

from cf2loc_jax.training.cache import main

if __name__ == "__main__":
    main()
