"""Optional dependencies, named once: which pip extra of ``ivfc`` brings each, and a one-line error when missing.

The core install (priors, datasets, raycast rendering) needs none of them; ``pip install 'ivfc[<extra>]'``
adds one (setup.cfg ``[options.extras_require]`` lists the same names).
"""
from __future__ import annotations

import importlib
import importlib.util

from .errors import IvfcError

# import name -> the extra that installs it
EXTRAS = {
    "torch": "train",
    "pyrender": "gl",
    "OpenGL": "gl",
    "pymeshlab": "meshlab",
    "matplotlib": "plots",
    "ray": "ray",
}


class MissingExtra(IvfcError, ImportError):
    """An optional dependency is not installed; the message names the pip extra that brings it."""


def install_hint(module: str) -> str:
    """The pip command that installs ``module`` (a top-level import name listed in :data:`EXTRAS`)."""
    return f"pip install 'ivfc[{EXTRAS[module]}]'"


def missing_message(module: str, what: str) -> str:
    """One line: ``<what> needs <module>, which is not installed: pip install 'ivfc[<extra>]'``."""
    return f"{what} needs {module}, which is not installed: {install_hint(module)}"


def available(module: str) -> bool:
    """Whether ``module`` can be imported (found on the path; not imported)."""
    return importlib.util.find_spec(module) is not None


def ensure(module: str, what: str) -> None:
    """:class:`MissingExtra` unless ``module`` is installed; checks without importing it (for early validation)."""
    if not available(module):
        raise MissingExtra(missing_message(module, what))


def require(module: str, what: str):
    """Import and return ``module``; :class:`MissingExtra` naming the extra if it (or a dependency) is absent.

    what : the feature that needs it, as the user asked for it (e.g. ``"--recon pymeshlab"``).
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        raise MissingExtra(missing_message(e.name if e.name in EXTRAS else module, what)) from None


def missing_extra(e: ModuleNotFoundError) -> str | None:
    """The extra whose package ``e`` failed to import, or None when it is not an optional dependency."""
    top = (e.name or "").split(".")[0]
    return EXTRAS.get(top)
