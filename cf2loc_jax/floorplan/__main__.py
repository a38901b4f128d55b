"""``python -m cf2loc_jax.floorplan``: the plan checker (:mod:`cf2loc_jax.floorplan.cli`)."""

import sys

from cf2loc_jax.floorplan.cli import main

if __name__ == "__main__":
    sys.exit(main())
