"""Drops MJX's two "Failed to import warp" lines when the optional Warp backend is absent.

``mujoco.mjx`` imports its optional Warp backend (``mujoco.mjx.warp``) on every
import and prints ``Failed to import warp: No module named 'warp'`` and
``Failed to import mujoco_warp: No module named 'warp'`` to standard output when
the ``warp`` package is not installed.  This project does not use that backend.
:func:`install` (run by ``import tpsn_jax.sim``) puts an import hook in front of
``sys.meta_path`` that runs that one module with its standard output caught and
writes every caught line back except those two (a Warp that is installed but
fails to load still prints its error).  Warnings, standard error and every other
module are left alone.  Set ``TPSN_JAX_SHOW_MJX_IMPORT=1`` to leave it all as is.
"""

import contextlib
import importlib.abc
import io
import os
import re
import sys

TARGET = "mujoco.mjx.warp"
# the optional backend is absent: the only lines dropped
NOISE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp(\.[\w.]+)?'$")


def filter_lines(text: str) -> str:
    """``text`` without the lines that only say the optional Warp backend is absent."""
    kept = [line for line in text.splitlines(keepends=True) if not NOISE.match(line.rstrip("\r\n"))]
    return "".join(kept)


@contextlib.contextmanager
def _filtered_stdout():
    real = sys.stdout
    caught = io.StringIO()
    sys.stdout = caught
    try:
        yield
    finally:
        sys.stdout = real
        rest = filter_lines(caught.getvalue())
        if rest:
            real.write(rest)


class _QuietLoader(importlib.abc.Loader):
    """Runs the wrapped loader's module with standard output filtered."""

    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        with _filtered_stdout():
            self._loader.exec_module(module)

    def __getattr__(self, name):  # resource readers, is_package, get_code ...
        return getattr(self._loader, name)


class _QuietFinder(importlib.abc.MetaPathFinder):
    def __init__(self, name):
        self.name = name

    def find_spec(self, fullname, path, target=None):
        if fullname != self.name:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _QuietLoader(spec.loader)
                return spec
        return None


def install(name: str = TARGET) -> bool:
    """Puts the filtering import hook for module ``name`` in front of ``sys.meta_path``.

    Returns:
      whether a hook was added (not when ``name`` is imported already, a hook for it
      is in place, or ``TPSN_JAX_SHOW_MJX_IMPORT`` is set).
    """
    if os.environ.get("TPSN_JAX_SHOW_MJX_IMPORT") not in (None, "", "0") or name in sys.modules:
        return False
    if any(isinstance(f, _QuietFinder) and f.name == name for f in sys.meta_path):
        return False
    sys.meta_path.insert(0, _QuietFinder(name))
    return True
