"""cf2loc-jax: CF2Loc coarse-to-fine visual floorplan localization in JAX/Flax.

Subpackages, lowest layer first (docs/architecture.md): ``core`` -> ``floorplan`` -> ``data`` ->
``synthetic`` -> ``models`` -> ``weights`` -> ``localization`` -> ``evaluation`` -> ``training``,
``tracking`` -> ``studies``; the top-level modules (``train``, ``evaluate``, ``localize``, ...) are
the ``python -m`` commands.
"""
