"""The ground floor: SE(2) geometry, the one-line input errors, argument validation, configs
(`ml_collections` files with `get_config()`), device runtime, meshes and shardings, multi-host
helpers, fault injection. Imports nothing else of the package."""
