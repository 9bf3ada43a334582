"""Locating the shipped package data (``assets/``), installed or from a source checkout."""

import importlib.resources
import pathlib


def asset_path(name: str):
    """A readable path (``Traversable``) to ``assets/<name>``.

    Installed packages map ``assets/`` to ``tpsn_jax.assets``; a source
    checkout used without installing (``PYTHONPATH=.``) falls back to the
    repository's ``assets/`` folder.
    """
    try:
        return importlib.resources.files("tpsn_jax.assets").joinpath(name)
    except ModuleNotFoundError:
        return pathlib.Path(__file__).resolve().parents[2] / "assets" / name
