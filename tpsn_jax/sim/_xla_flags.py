"""The XLA CPU flag that batched MJX needs on jaxlib 0.7.1 - 0.11.0.

On those jaxlib releases ``jax.vmap`` of MJX steps runs 300-1000x slower on
CPU unless ``--xla_cpu_use_fusion_emitters=false`` is set (google-deepmind/mujoco
#2957, jax-ml/jax #33761); jaxlib >= 0.11.1 removed the flag and aborts when it
is given, so it is added only for the affected versions, read from the package
metadata without importing jax.  XLA reads ``XLA_FLAGS`` once, when jax's CPU
backend starts, so :func:`apply` (run by ``import tpsn_jax.sim``) adds the flag
only while no backend has started, and :func:`warn_if_missing` (run where an
MJX model is first built) warns once when MJX is about to run on a CPU backend
that started without it.  ``import tpsn_jax`` (the registration core) leaves
``XLA_FLAGS`` alone.  Set ``TPSN_JAX_NO_XLA_FLAG=1`` to turn both off.
"""

import importlib.metadata
import os
import sys
import warnings

FLAG = "--xla_cpu_use_fusion_emitters=false"
_warned = False


def _version_tuple(text):
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def needs_flag() -> bool:
    """Whether the installed jaxlib is one of the releases that need the flag."""
    try:
        version = _version_tuple(importlib.metadata.version("jaxlib"))
    except importlib.metadata.PackageNotFoundError:
        return False
    return (0, 7, 1) <= version <= (0, 11, 0)


def _disabled() -> bool:
    return os.environ.get("TPSN_JAX_NO_XLA_FLAG") not in (None, "", "0")


def _flag_given() -> bool:
    # any value the user chose (true or false) is respected
    return "xla_cpu_use_fusion_emitters" in os.environ.get("XLA_FLAGS", "")


def _backends_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a jax without this module
        return True
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else True


def apply() -> bool:
    """Adds the flag to ``XLA_FLAGS`` if it is needed and can still take effect.

    Returns:
      whether ``XLA_FLAGS`` was changed.
    """
    if _disabled() or _flag_given() or not needs_flag() or _backends_started():
        return False
    current = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = (current + " " + FLAG).strip()
    return True


def warn_if_missing() -> None:
    """Warns once if MJX is about to run on a CPU backend that started without the flag."""
    global _warned
    if _warned or _disabled() or _flag_given() or not needs_flag():
        return
    import jax

    if jax.default_backend() != "cpu":
        return
    _warned = True
    jaxlib = importlib.metadata.version("jaxlib")
    warnings.warn(
        f"jax's CPU backend started without XLA_FLAGS={FLAG}, which batched MJX needs on "
        f"jaxlib {jaxlib} (vmapped MJX steps run several hundred times slower without it). "
        f"Fix: set XLA_FLAGS={FLAG} in the environment before starting Python, or import "
        f"tpsn_jax.sim before running any jax computation (set TPSN_JAX_NO_XLA_FLAG=1 to "
        f"silence this).", RuntimeWarning, stacklevel=3)
