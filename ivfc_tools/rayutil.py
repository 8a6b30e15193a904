"""Joining a Ray cluster for the optional ``--executor ray`` paths (``ivfc render``, ``ivfc datasets labels``).

Ray is an extra (``pip install 'ivfc[ray]'``), imported only here and only when asked for.
"""
from __future__ import annotations

from .errors import IvfcError


class RayUnavailable(IvfcError, RuntimeError):
    """Ray is not installed, or the cluster cannot be joined (one line)."""


def init_ray(address: str | None):
    """Join the Ray cluster at ``address`` (None: $RAY_ADDRESS, else start a local Ray; a Ray already
    initialized in this process is used as it is); returns the ``ray`` module."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--executor ray needs Ray: pip install 'ivfc[ray]' (on the driver and every node)") \
            from None
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise RayUnavailable(f"--ray-address {address}: cannot join Ray ({str(e).splitlines()[0]})") from None
    return ray


def task_error(e) -> str:
    """One line for a failed Ray task: the task's own exception when it is an IvfcError, else Ray's first line."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, (IvfcError, OSError)):
        return str(cause)
    text = str(e).strip()
    return f"Ray task failed: {text.splitlines()[0] if text else type(e).__name__}"
