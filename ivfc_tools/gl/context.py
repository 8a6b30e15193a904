"""Headless OpenGL set-up, in one place: platform choice, the numpy-2 shim, MSAA off.

Import pyrender only through :func:`pyrender_module` so that ``PYOPENGL_PLATFORM`` is chosen before
PyOpenGL loads (EGL first, OSMesa as fallback; ``IVFC_GL=egl|osmesa`` forces one).
"""
from __future__ import annotations

import os
import types

import numpy as np

from ..extras import require

_PLATFORM: str | None = None


def _egl_works() -> bool:
    """Probe EGL in a subprocess (a failed EGL init can poison the current process)."""
    import subprocess
    import sys

    code = (
        "import os; os.environ['PYOPENGL_PLATFORM']='egl'\n"
        "import numpy as np; np.infty = np.inf\n"
        "import pyrender; r = pyrender.OffscreenRenderer(8, 8); r.delete()\n"
    )
    try:
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def choose_platform(prefer: str | None = None) -> str:
    """Pick and export PYOPENGL_PLATFORM ('egl' or 'osmesa'); must run before OpenGL is imported.

    Order: ``prefer``, ``$IVFC_GL``, an already-set ``$PYOPENGL_PLATFORM``, then EGL if it initializes, else
    OSMesa. Returns the platform in effect (it cannot change once PyOpenGL is loaded).
    """
    global _PLATFORM
    if _PLATFORM is not None:
        return _PLATFORM
    want = prefer or os.environ.get("IVFC_GL") or os.environ.get("PYOPENGL_PLATFORM")
    if want not in ("egl", "osmesa"):
        want = "egl" if _egl_works() else "osmesa"
    os.environ["PYOPENGL_PLATFORM"] = want
    _PLATFORM = want
    return want


def pyrender_module(prefer: str | None = None):
    """The pyrender module, imported after the platform choice and with the numpy-2 shim applied."""
    choose_platform(prefer)
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 uses np.infty (removed in numpy 2)
    return require("pyrender", "GL rendering (EGL / OSMesa)")


def set_msaa(offscreen_renderer, samples: int) -> None:
    """Set the sample count of a pyrender OffscreenRenderer's offscreen framebuffer (0 = single-sampled).

    pyrender 0.1.45 always renders offscreen into a 4x multisampled framebuffer, which blends silhouettes
    with the background and perturbs depth by ~1e-3 m; coordinate and depth rendering need 0 samples, lit
    RGB may use 4. Takes effect at the next render (the framebuffer is rebuilt when the count changes).
    """
    import pyrender.renderer as prr

    inner = offscreen_renderer._renderer
    if getattr(inner, "_ivfc_samples", None) == samples:
        return
    if not hasattr(inner, "_ivfc_samples"):
        original = type(inner)._configure_main_framebuffer
        storage = prr.glRenderbufferStorageMultisample

        def _configure(self):
            n = self._ivfc_samples
            prr.glRenderbufferStorageMultisample = lambda target, _n, fmt, w, h: storage(target, n, fmt, w, h)
            try:
                original(self)
            finally:
                prr.glRenderbufferStorageMultisample = storage

        inner._configure_main_framebuffer = types.MethodType(_configure, inner)
    elif inner._main_fb is not None:
        offscreen_renderer._platform.make_current()
        inner._delete_main_framebuffer()
    inner._ivfc_samples = samples
