"""``python -m cf2loc_jax.track``: track one camera walk through its floorplan (:func:`cf2loc_jax.tracking.track.main`)."""

from cf2loc_jax.tracking.track import main

if __name__ == "__main__":
    main()
