"""Torch's CPU thread count for a run, from the cores other processes leave free.

torch starts as many intra-op threads as the machine has cores. When other processes use
some of them, every parallel kernel waits at its barrier for the thread that was not
scheduled: on the 2-core development machine with two other runs beside it,
``connected_components`` on 2 threads took 3-15x scipy's time, on 1 thread 0.7-1.1x.
So a run takes the cores nobody else is using, at least one; with ``threads`` set it
takes that many. The choice is made once, when a run starts.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from pathlib import Path

import torch

from .errors import ConfigError


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one, else all)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def busy_cores() -> float:
    """How many cores other processes keep busy: the 1-minute load average, or the processes
    runnable right now (Linux's /proc/loadavg, this one left out) when more.

    The load average lags by about a minute, so a run started beside another that has
    just started would not see it; the count of the moment does. 0 where neither is known.
    """
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # Windows
        load = 0.0
    try:
        running = int(Path("/proc/loadavg").read_text().split()[3].split("/")[0]) - 1
    except (OSError, IndexError, ValueError):
        running = 0
    return max(load, float(running))


def free_cores() -> int:
    """Usable cores minus the busy ones, at least 1 (a core counts as free when less than half busy)."""
    cores = usable_cores()
    return max(1, min(cores, math.floor(cores - busy_cores() + 0.5)))


def choose_threads(threads: int) -> int:
    """The thread count for a run: ``threads`` itself, or ``free_cores()`` for 0."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ConfigError(f"threads: expected an integer >= 0 (0: from the free cores), got {threads!r}")
    return threads or free_cores()


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[int]:
    """Run the block with ``torch.set_num_threads(choose_threads(threads))``; restores the count after.

    Yields the thread count chosen.
    """
    n = choose_threads(threads)
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)
