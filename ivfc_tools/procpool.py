"""An ordered parallel map over worker processes, each talking to the main process over its own pipe.

``multiprocessing.Pool`` passes every result through handler threads and queues in the main process; a plain
duplex pipe per worker costs the main process far less CPU per result, which matters when it shares the
machine's cores with the workers. Tasks go out in order, at most ``depth`` outstanding per worker (the
next to whichever worker answers first); results come back in task order.

No worker outlives the main process: each closes the parent ends of the pipes it inherited (a forked worker
holding its own pipe's other end never sees end-of-file) and, on Linux, asks the kernel to SIGKILL it when the
process that started it dies (``prctl(PR_SET_PDEATHSIG)``), so a kill -9 of the main process leaves nothing
behind (a forked worker would otherwise also keep the fork server alive through the descriptors it inherited).
"""
from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import signal
import sys
import traceback

from .errors import IvfcError


class WorkerError(IvfcError, RuntimeError):
    """A worker raised (message: its exception, one line) or died."""


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int | None = None) -> None:
    """Linux: have the kernel SIGKILL this process when its parent dies; if the parent is already gone (it died
    before the request: ``getppid()`` is no longer ``parent_pid``), exit now. Elsewhere a no-op.

    The death signal fires when the *thread* that forked this process ends: workers are started from the main
    thread."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl in this libc: the pipe's end-of-file still stops the loop
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(0)


def _loop(conn, initializer, initargs, fn, parent_pid=None, inherited=()) -> None:
    """A worker: ``parent_pid`` the process that started it (None: a fork server did), ``inherited`` the parent
    ends of pipes a forked worker inherited (closed here)."""
    die_with_parent(parent_pid)
    for c in inherited:
        c.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle (it stops us)
    # terminate() must end us: a forked worker inherits its parent's SIGTERM handler (Ray's driver, a trainer)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        initializer(*initargs)
    except BaseException as e:  # report and exit: the main process raises it
        conn.send((-1, None, f"worker start-up failed: {type(e).__name__}: {e}"))
        return
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        idx, task = msg
        try:
            conn.send((idx, fn(task), None))
        except BaseException as e:
            last = traceback.extract_tb(e.__traceback__)[-1]
            conn.send((idx, None, f"{type(e).__name__}: {e} ({last.filename}:{last.lineno})"))


class OrderedWorkers:
    """``n`` processes of start method ``method`` ('fork' or 'spawn'), each running ``initializer(*initargs)``
    once, then ``fn(task)`` per task. ``fn`` and ``initializer`` must be module-level functions."""

    def __init__(self, n: int, method: str, initializer, initargs: tuple, fn, depth: int = 2):
        ctx = mp.get_context(method)
        self.depth = depth
        self.conns, self.procs = [], []
        parent = None if method == "forkserver" else os.getpid()
        for _ in range(n):
            here, there = ctx.Pipe(duplex=True)
            inherited = (*self.conns, here) if method == "fork" else ()
            p = ctx.Process(target=_loop, args=(there, initializer, initargs, fn, parent, inherited), daemon=True)
            p.start()
            there.close()
            self.conns.append(here)
            self.procs.append(p)

    def imap(self, tasks):
        """Results of ``fn`` over ``tasks`` in task order; WorkerError if a worker fails or dies."""
        tasks = list(tasks)
        nxt, emit = 0, 0
        done: dict[int, object] = {}
        pending = {c: 0 for c in self.conns}

        def feed(c):
            nonlocal nxt
            while pending[c] < self.depth and nxt < len(tasks):
                try:
                    c.send((nxt, tasks[nxt]))
                except OSError:  # its end of the pipe is gone
                    raise WorkerError("a render worker died (killed, out of memory or crashed)") from None
                pending[c] += 1
                nxt += 1

        for c in self.conns:
            feed(c)
        while emit < len(tasks):
            while emit in done:
                yield done.pop(emit)
                emit += 1
            if emit >= len(tasks):
                break
            for c in mpc.wait([c for c in self.conns if pending[c]]):
                try:
                    idx, res, err = c.recv()
                except (EOFError, OSError):
                    raise WorkerError("a render worker died (killed, out of memory or crashed)") from None
                if err is not None:
                    raise WorkerError(err)
                pending[c] -= 1
                done[idx] = res
                feed(c)

    def close(self) -> None:
        """Stop the workers (idempotent): a polite stop, then terminate what is left."""
        for c in self.conns:
            try:
                c.send(None)
            except OSError:
                pass
        for p in self.procs:
            p.join(timeout=2)
            if p.is_alive():
                p.terminate()
                p.join()
        for c in self.conns:
            c.close()
        self.conns, self.procs = [], []

    def terminate(self) -> None:
        for p in self.procs:
            if p.is_alive():
                p.terminate()
        for p in self.procs:
            p.join()
        for c in self.conns:
            c.close()
        self.conns, self.procs = [], []
