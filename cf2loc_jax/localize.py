"""``python -m cf2loc_jax.localize IMG FLOORPLAN --checkpoint DIR``: localize a photo on a floorplan
(:func:`cf2loc_jax.localization.localize.main`, its picture drawn by :mod:`cf2loc_jax.evaluation.viz`)."""

from cf2loc_jax.core.errors import cli
from cf2loc_jax.evaluation import viz
from cf2loc_jax.localization import localize as work


def write_picture(path: str, fields: dict) -> None:
    viz.write_png(path, viz.draw_localization(**fields))


@cli
def main(argv: list[str] | None = None) -> None:
    work.main(argv, write_picture)


if __name__ == "__main__":
    main()
