"""Optional per-stage timing of a render run, for ``bench/render_bench.py``.

A run books its stages on the clock it is given: :data:`NO_CLOCK` (the default, every method a no-op) or a
:class:`StageClock`, which makes the worker processes time their stages too and send the totals back with each
frame's results.
"""
from __future__ import annotations

import time

STAGES = ("read", "mesh", "render", "encode", "ipc", "write")
"""read: decoding a frame's images; mesh: loading meshes into a worker's cache (once per mesh and worker);
render: maps + RGB crop; encode: EXR + PNG + JSON; ipc: a worker process's time between its tasks (sending the
previous frame's results, receiving this frame); write: the main process adding samples to the shard."""


class NoClock:
    """A clock that records nothing (``enabled`` False)."""

    enabled = False

    def begin(self) -> None:
        pass

    def start(self, stage: str) -> None:
        pass

    def stop(self) -> None:
        pass

    def add(self, totals: dict | None) -> None:
        pass

    def frame_done(self, n_items: int) -> None:
        pass


NO_CLOCK = NoClock()


class StageClock(NoClock):
    """Per-stage wall (perf_counter) and CPU (process_time, GL driver threads included) seconds, and when (wall
    and this process's CPU) the first and last frames' results arrived."""

    enabled = True

    def __init__(self):
        self.wall = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self._stage = None
        self.t_begin = time.perf_counter()
        self.t_first = self.t_last = None
        self.c_first = None
        self.n_first = self.n_items = 0

    def begin(self) -> None:
        """The run starts now (start-up is counted from here)."""
        self.t_begin = time.perf_counter()

    def start(self, stage: str) -> None:
        self._stage, self._w, self._c = stage, time.perf_counter(), time.process_time()

    def stop(self) -> None:
        self.wall[self._stage] += time.perf_counter() - self._w
        self.cpu[self._stage] += time.process_time() - self._c

    def totals(self) -> dict:
        """{'wall': {stage: s}, 'cpu': {stage: s}}: what a worker process sends back."""
        return {"wall": dict(self.wall), "cpu": dict(self.cpu)}

    def add(self, totals: dict | None) -> None:
        """Add a worker's :meth:`totals`."""
        for k in STAGES:
            self.wall[k] += totals["wall"][k]
            self.cpu[k] += totals["cpu"][k]

    def frame_done(self, n_items: int) -> None:
        """The results of one frame (``n_items`` items) arrived in the main process."""
        self.t_last = time.perf_counter()
        if self.t_first is None:
            self.t_first, self.n_first, self.c_first = self.t_last, n_items, time.process_time()
        self.n_items += n_items

    @property
    def startup(self) -> float:
        """Seconds from :meth:`begin` to the first frame's results (planning, priors, worker start-up)."""
        return (self.t_first if self.t_first is not None else time.perf_counter()) - self.t_begin

    @property
    def steady(self) -> float:
        """Items/s from the first frame's results to the last (start-up and the final shard's close excluded)."""
        if self.t_first is None or self.t_last <= self.t_first:
            return 0.0
        return (self.n_items - self.n_first) / (self.t_last - self.t_first)
