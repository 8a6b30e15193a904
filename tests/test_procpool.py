"""procpool.OrderedWorkers: results in task order whatever the timing; failures and deaths reported."""
import os
import time

import pytest

from ivfc_tools.procpool import OrderedWorkers, WorkerError

_STATE = {}


def _init(tag):
    _STATE["tag"] = tag


def _bad_init(tag):
    raise ValueError(f"no prior for {tag}")


def _task(x):
    if x == "boom":
        raise KeyError("frame 7")
    if x == "die":
        os._exit(3)
    time.sleep((x * 7919 % 5) * 0.002)  # uneven durations: workers finish out of order
    return x, _STATE["tag"], os.getpid()


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_results_in_task_order(method):
    w = OrderedWorkers(2, method, _init, ("t",), _task, depth=3)
    try:
        got = list(w.imap(range(40)))
    finally:
        w.close()
    assert [g[0] for g in got] == list(range(40)) and {g[1] for g in got} == {"t"}
    assert len({g[2] for g in got}) == 2  # both workers did some


def test_task_error_and_death_and_start_failure():
    w = OrderedWorkers(2, "fork", _init, ("t",), _task)
    try:
        with pytest.raises(WorkerError, match=r"KeyError: 'frame 7'"):
            list(w.imap([1, 2, "boom", 3]))
    finally:
        w.terminate()
    w = OrderedWorkers(2, "fork", _init, ("t",), _task)
    try:
        with pytest.raises(WorkerError, match="died"):
            list(w.imap([1, 2, "die", 3, 4]))
    finally:
        w.terminate()
    w = OrderedWorkers(1, "fork", _bad_init, ("mug",), _task)
    try:
        with pytest.raises(WorkerError, match="start-up failed: ValueError: no prior for mug"):
            list(w.imap([1]))
    finally:
        w.close()
