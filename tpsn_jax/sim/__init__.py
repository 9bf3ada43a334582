"""Simulated manipulation tasks in MuJoCo MJX (the registration core never imports this).

``tpsn_jax.sim.insertion`` is the PR2 needle-insertion task of the TPSN paper;
``tpsn_jax.sim.episodes`` runs batches of registration + transfer + physics
episodes; ``tpsn_jax.sim.model`` builds the scene's MJCF.
"""
