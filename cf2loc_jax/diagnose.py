"""``python -m cf2loc_jax.diagnose``: look inside stage 1: its attention and what the photo changes (:func:`cf2loc_jax.studies.diagnose.main`)."""

from cf2loc_jax.studies.diagnose import main

if __name__ == "__main__":
    main()
