"""XLA CPU flag needed by batched MJX on jaxlib 0.7.1 - 0.11.0 (set before jax initialises).

On those jaxlib releases ``jax.vmap`` of MJX steps runs 300-1000x slower on
CPU unless ``--xla_cpu_use_fusion_emitters=false`` is set (google-deepmind/mujoco
#2957, jax-ml/jax #33761); jaxlib >= 0.11.1 removed the flag and aborts when it
is given, so it is added only for the affected versions, read from the package
metadata without importing jax.  The registration core runs as fast with it
(and compiles faster) on the pinned jaxlib.  It only takes effect if tpsn_jax is
imported before jax runs its first computation; set ``TPSN_JAX_NO_XLA_FLAG=1``
to leave ``XLA_FLAGS`` alone.
"""

import importlib.metadata
import os

_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _version_tuple(text):
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def _needs_flag():
    try:
        version = _version_tuple(importlib.metadata.version("jaxlib"))
    except importlib.metadata.PackageNotFoundError:
        return False
    return (0, 7, 1) <= version <= (0, 11, 0)


if not os.environ.get("TPSN_JAX_NO_XLA_FLAG") and _needs_flag():
    current = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in current:
        os.environ["XLA_FLAGS"] = (current + " " + _FLAG).strip()
