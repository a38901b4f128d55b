"""Vector floorplans: the ``Floorplan`` record and its rasters (:mod:`.plan`), plane geometry and
the door-gap cut (:mod:`.geometry`), the checker and its safe repairs (:mod:`.check`, CLI in
:mod:`.cli`), and F3Loc's depth rays (:mod:`.rays`). Depends only on :mod:`cf2loc_jax.core`."""
