"""``python -m cf2loc_jax.ablate``: the paper's ablation tables on the synthetic benchmark (:func:`cf2loc_jax.studies.ablate.main`)."""

from cf2loc_jax.studies.ablate import main

if __name__ == "__main__":
    main()
