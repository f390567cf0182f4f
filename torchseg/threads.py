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
import time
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
    """How many cores other processes keep busy now: the usable cores' CPU time over a short sample
    (``SAMPLE_SECONDS`` of Linux's /proc/stat, this process's own time left out), or the processes
    runnable just before or just after it (/proc/loadavg, this one left out) when more.

    Where /proc/stat cannot be read (macOS, Windows) the 1-minute load average stands in for the
    sample. That average lags: it still counts a run that ended a minute ago (an idle machine just
    after a benchmark showed 1.3 busy cores of 2, and a run there took 1 thread), and misses one that
    has just started. 0 where nothing is known.
    """
    # the processes runnable before and after the sample too: a run started with this one, sampling
    # at the same time (asleep), is runnable at one of those moments
    running = _running_others()
    sampled = _sampled_busy(SAMPLE_SECONDS)
    if sampled is None:
        try:
            sampled = os.getloadavg()[0]
        except (AttributeError, OSError):  # Windows
            sampled = 0.0
    return max(sampled, float(running), float(_running_others()))


def _running_others() -> int:
    """Tasks runnable at this moment (Linux's /proc/loadavg) less this process's own runnable threads (torch's
    workers spin a while after a parallel region); 0 where unknown."""
    try:
        runnable = int(Path("/proc/loadavg").read_text().split()[3].split("/")[0])
    except (OSError, IndexError, ValueError):
        return 0
    return max(0, runnable - _own_running())


def _own_running() -> int:
    """This process's runnable threads, at least 1 (the one asking)."""
    own = 0
    for task in Path("/proc/self/task").glob("*/stat"):
        try:
            own += task.read_text().rsplit(")", 1)[1].split()[0] == "R"
        except (OSError, IndexError):
            continue
    return max(own, 1)


#: Seconds of CPU time sampled by ``busy_cores`` (once, when a run starts).
SAMPLE_SECONDS = 0.25


def _sampled_busy(seconds: float) -> float | None:
    """Cores of the usable ones busy over ``seconds`` with other processes' work, from /proc/stat; None
    where it cannot be read."""
    before, own_before, start = _busy_ticks(), _own_seconds(), time.monotonic()
    if before is None:
        return None
    time.sleep(seconds)
    after, own_after, elapsed = _busy_ticks(), _own_seconds(), time.monotonic() - start
    if after is None or elapsed <= 0:
        return None
    busy = (after - before) / os.sysconf("SC_CLK_TCK") - (own_after - own_before)
    return max(0.0, busy / elapsed)


def _busy_ticks() -> int | None:
    """Clock ticks the usable cores spent busy since boot (user, nice, system, irq, softirq, steal), or None."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    try:
        usable = os.sched_getaffinity(0)
    except AttributeError:
        usable = None
    total, found = 0, False
    for line in lines:
        name, *fields = line.split() or [""]
        if not (name.startswith("cpu") and name[3:].isdigit()) or (usable is not None and int(name[3:]) not in usable):
            continue
        try:
            user, nice, system, _idle, _iowait, irq, softirq, steal = (int(v) for v in (fields + ["0"] * 8)[:8])
        except ValueError:  # not the layout of proc(5): unknown
            return None
        total += user + nice + system + irq + softirq + steal
        found = True
    return total if found else None


def _own_seconds() -> float:
    t = os.times()
    return t.user + t.system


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
