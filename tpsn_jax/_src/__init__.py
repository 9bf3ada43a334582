"""Implementation modules of tpsn_jax (private: import from ``tpsn_jax``)."""
