"""Package data of tpsn_jax (shipped clouds and models); no code."""
