"""Unpickling that never runs code from the file: a whitelist of the globals dataset and results pickles hold.

A pickle names callables (``module.name``) that the loader calls with arguments from the file, so a crafted
``_label.pkl`` can run ``os.system``. :func:`load_pickle` admits only what the SPD ``_label.pkl``, NOCS gts and
results pkls, Wild6D annotations and ``mug_meta.pkl`` contain, as Python 2 and 3 write them:

* builtin containers, numbers, strings and bytes (``dict``/``list``/``tuple``/``str``/... need no global;
  ``set``, ``frozenset``, ``complex``, ``bytearray``, ``bytes`` and ``collections.OrderedDict`` do);
* numpy arrays, dtypes and scalars under the module paths of numpy 1 (``numpy.core``) and numpy 2
  (``numpy._core``), both mapped to the installed numpy;
* ``_codecs.encode(text, 'latin1')``, which Python 3 writes for ``bytes`` at protocols 0-2 (array data in a
  protocol-2 pickle), restricted to the latin-1 codec.

Any other global raises :class:`UnsafePickleError` before it is looked up, let alone called. Python 2 pickles
(the NOCS / SPD releases) are read with ``encoding="latin1"``, which numpy decodes its array bytes from.
"""
from __future__ import annotations

import codecs
import collections
import io
import pickle
from pathlib import Path

import numpy as np

from .errors import IvfcError


class UnsafePickleError(IvfcError):
    """A pickle names a global outside the whitelist; ``str(e)`` is ``<file>: refused pickle global <name>``.

    Not a per-file data error: a dataset holding one is hostile, so readers let it stop the command."""

    def __init__(self, path, name: str):
        self.path, self.name = Path(path), name
        super().__init__(f"{self.path}: refused pickle global {name}")


class _Refused(pickle.UnpicklingError):
    def __init__(self, name: str):
        self.name = name
        super().__init__(f"refused pickle global {name}")


def _latin1_encode(text, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as pickles of ``bytes`` use it: a str and the latin-1 codec only."""
    if not isinstance(text, str) or codecs.lookup(encoding).name != "iso8859-1" or errors != "strict":
        raise pickle.UnpicklingError(f"_codecs.encode only decodes latin-1 text here, not {encoding!r}")
    return text.encode("latin-1")


def _from_latin1(kind):
    """``bytes`` / ``bytearray`` as pickles call them: no argument, a bytes-like, or (str, 'latin-1')."""

    def make(*args):
        if not args:
            return kind()
        if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
            return kind(args[0])
        if len(args) == 2:
            return kind(_latin1_encode(*args))
        raise pickle.UnpicklingError(f"{kind.__name__}{args!r:.60} is not how a pickle stores bytes")

    return make


def _numpy_globals() -> dict[tuple[str, str], object]:
    core = np._core if hasattr(np, "_core") else np.core  # numpy >= 2 | numpy 1.x, without numpy 2's shim warning
    found = {"_reconstruct": core.multiarray._reconstruct, "scalar": core.multiarray.scalar,
             "_frombuffer": core.numeric._frombuffer}
    out = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for pkg in ("numpy.core", "numpy._core"):
        out.update({(f"{pkg}.{'numeric' if n == '_frombuffer' else 'multiarray'}", n): f for n, f in found.items()})
    return out


_ALLOWED: dict[tuple[str, str], object] = {
    **{(m, n): f for m in ("builtins", "__builtin__") for n, f in (
        ("set", set), ("frozenset", frozenset), ("complex", complex),
        ("bytes", _from_latin1(bytes)), ("bytearray", _from_latin1(bytearray)))},
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _latin1_encode,
    **_numpy_globals(),
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("persistent ids are not supported")


def loads(data: bytes, path="<bytes>", encoding: str = "latin1"):
    """Unpickle ``data`` admitting only the whitelisted globals; UnsafePickleError naming ``path`` otherwise.

    Other failures (truncated or not a pickle) raise what ``pickle`` raises, for the caller to word."""
    try:
        return _Unpickler(io.BytesIO(data), encoding=encoding).load()
    except _Refused as e:
        raise UnsafePickleError(path, e.name) from None


def load_pickle(path, encoding: str = "latin1"):
    """:func:`loads` of a file's bytes (OSError if unreadable)."""
    return loads(Path(path).read_bytes(), path, encoding)
