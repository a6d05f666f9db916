"""Process settings for the real-time-ish loops of both sides (controller and emulator)."""

from __future__ import annotations

import gc
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def quiet_gc() -> Iterator[None]:
    """Collect the young generations, then move every object alive so far out of the collector's sight for the
    loop's duration.

    Why: right after start-up (numpy, pyarrow, python-can, cantools imported) the heap holds several hundred
    thousand objects, and the first full collection inside the loop stops the process for 5-10 ms, more than the
    controller's 5-period staleness limit at 1 kHz. Frozen objects are never scanned, so the collections that
    still run inside the loop only see the loop's own short-lived garbage and take microseconds. Only the young
    generations are collected first: a full collection of that heap took 48 ms per run in an experiment's worker
    (18 of them in ``hil experiment paper``), and garbage already in the oldest generation is collected by the
    collector as usual once :func:`gc.unfreeze` hands it back.
    """
    gc.collect(1)
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


RT_PRIORITY = 10
"""SCHED_FIFO priority of the loop processes: above every normal process, far below the kernel's own threads."""


def raise_priority(priority: int = RT_PRIORITY) -> str:
    """Put the calling process's loop under SCHED_FIFO when the OS allows it; returns what was done, in words.

    Why: on a shared machine the normal scheduler hands the CPU to whatever else is runnable (a Rerun logger,
    a compiler, the test runner) in slices of several milliseconds, longer than the controller's staleness limit
    and a good part of the drive's 20 ms watchdog. Both loop processes sleep in ``recv`` most of the time, so a
    real-time class costs the rest of the machine little. SCHED_RESET_ON_FORK keeps children (the Rerun logger,
    the demo's emulator) in the normal class. Without the privilege (not root, no CAP_SYS_NICE, or not Linux)
    nothing changes and the loop runs as before. ``HIL_SCHED=normal`` in the environment opts out.
    """
    if os.environ.get("HIL_SCHED", "fifo").lower() == "normal":
        return "normal scheduling (HIL_SCHED=normal)"
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return "normal scheduling (this OS has no SCHED_FIFO)"
    policy |= getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return f"normal scheduling (SCHED_FIFO not permitted: {exc.strerror or exc})"
    return f"SCHED_FIFO priority {priority}"


def usable_cpus() -> list[int]:
    """The CPUs this thread may run on (all of them where the OS has no affinity API)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def _idle_ticks() -> dict[int, int]:
    """Per-CPU idle + iowait ticks from /proc/stat (Linux); empty elsewhere."""
    out: dict[int, int] = {}
    try:
        with open("/proc/stat", encoding="ascii") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    parts = line.split()
                    out[int(parts[0][3:])] = int(parts[4]) + int(parts[5])
    except (OSError, ValueError, IndexError):
        return {}
    return out


def quietest_cpu(window_s: float = 0.03) -> int:
    """The usable CPU that was idle the most over the next ``window_s`` (the last usable one where that cannot be
    read). Why: on a shared machine another user's SCHED_FIFO loop can hold a core, and a thread pinned to it waits."""
    cpus = usable_cpus()
    before = _idle_ticks()
    time.sleep(window_s)
    after = _idle_ticks()
    idle = {c: after.get(c, 0) - before.get(c, 0) for c in cpus if c in before and c in after}
    if not idle or len(set(idle.values())) == 1:
        return max(cpus)
    return max(idle, key=lambda c: (idle[c], c))


@contextmanager
def pinned(cpus: set[int] | None = None) -> Iterator[set[int] | None]:
    """Run the calling thread, and every thread it starts meanwhile, on ``cpus`` (default: one CPU, the one idle
    the most right now, :func:`quietest_cpu`); the previous affinity is restored on exit. Yields the set used, None
    where the OS cannot pin.

    Why: a lockstep run with both sides in one process (virtual bus, the drive in a thread) is strictly serial,
    one side waits while the other works. On one core handing over is a context switch; across two cores it is a
    cross-processor wake-up, which this VM makes 20-100 us and which made a run's throughput vary threefold from
    run to run (``hil bench --only loop``). Linux's affinity is per thread; a thread inherits its creator's.
    """
    if not hasattr(os, "sched_setaffinity"):
        yield None
        return
    before = os.sched_getaffinity(0)
    use = set(cpus) if cpus is not None else {quietest_cpu()}
    try:
        os.sched_setaffinity(0, use)
    except OSError:
        yield None
        return
    try:
        yield use
    finally:
        os.sched_setaffinity(0, before)
