"""Simulated manipulation tasks in MuJoCo: C or MJX (the registration core never imports this).

``tpsn_jax.sim.insertion`` is the PR2 needle-insertion task of the TPSN paper
(``tpsn_jax.sim.model`` builds its MJCF; ``insertion.build_model`` the models
every rollout and IK call takes);
the whiteboard-erasing task (force-based manipulation with learned variable
impedance, seed 001 §2.6) is ``tpsn_jax.sim.erasing_scene`` (scene and models),
``erasing_control`` (controllers), ``erasing_rollout`` (MJX rollouts, metrics),
``erasing_demos`` (recorded demonstrations) and ``erasing_experiment``;
``tpsn_jax.sim.rope_pipe`` and ``tpsn_jax.sim.towel`` are the seed's other force
tasks (tightening a rope around a pipe, straightening and folding towels) with
MuJoCo's C deformables and two free grippers (``tpsn_jax.sim.deformable``);
``tpsn_jax.sim.methods`` is the one table of registration methods (the core's
names) that episodes, experiment, tuning and curved_table use;
``tpsn_jax.sim.surrogate`` scores an insertion from the warp alone (a
differentiable stand-in for the simulator) and ``tpsn_jax.sim.tuning`` tunes
hyper-parameters and normal weights on it by gradient;
``tpsn_jax.sim.episodes`` runs batches of registration + transfer + physics
episodes on MJX or on MuJoCo's threaded C simulator (``tpsn_jax.sim.mujoco_physics``),
with the arm's IK in ``tpsn_jax.sim.kinematics``.
"""

# the CPU flag batched MJX needs, while jax has not started a backend (see _xla_flags)
from tpsn_jax.sim import _xla_flags as _xla_flags  # noqa: E402

_xla_flags.apply()

# MJX's "Failed to import warp" lines when its optional Warp backend is absent (see _quiet_mjx)
from tpsn_jax.sim import _quiet_mjx as _quiet_mjx  # noqa: E402

_quiet_mjx.install()
