"""Real-time settings of the daemon's process: the garbage collector, the CPU scheduler and its CPUs.

* ``freeze_heap``: ``gc.freeze()`` once a run has started: everything alive then (modules, config, the
  drivers, the plant) moves to the permanent generation, so the collections during the run scan only
  what the run itself allocates, and a full collection no longer walks the whole heap in one tick.
* ``use_fifo_scheduler``: SCHED_FIFO for the calling thread (the event loop's): ordinary processes no
  longer preempt it. It needs CAP_SYS_NICE (root, or an ``rtprio`` limit); where it is not permitted,
  the caller gets the reason and the daemon runs as before. Threads started later inherit it, so
  long work handed to a thread drops it first (``use_normal_scheduler``).
* ``reserve_cpu_for_loop``: this process on one CPU, its helper processes (the log writer, the live
  view: ``place_helper``) on the others, so that their work never runs on the loop's core between two
  ticks and leaves the loop's code cold in its caches.
"""

from __future__ import annotations

import gc
import os


def freeze_heap() -> None:
    gc.collect()
    gc.freeze()


def use_fifo_scheduler(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread; None, or why it was not possible."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        return f"SCHED_FIFO {priority} not set: {exc}"
    return None


def use_normal_scheduler() -> None:
    """Back to SCHED_OTHER for the calling thread (a no-op where it already runs there)."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


_helper_cpus: frozenset[int] | None = None  # where helper processes go, once a CPU is reserved for the loop


def reserve_cpu_for_loop(cpu: int) -> None:
    """Pin this process (the control loop, the drivers, an in-process simulator) to ``cpu``; the helper
    processes started from now on go to the CPUs it was allowed besides. ValueError (one line) for a CPU
    this process may not use, or when no other would be left."""
    global _helper_cpus
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        raise ValueError(f"CPU {cpu} is not one of this process's CPUs {sorted(allowed)}")
    if len(allowed) < 2:
        raise ValueError(f"CPU {cpu} is this process's only one: no CPU would be left for its helpers")
    os.sched_setaffinity(0, {cpu})
    _helper_cpus = frozenset(allowed - {cpu})


def helper_cpus() -> frozenset[int] | None:
    """The CPUs of the helper processes; None unless a CPU was reserved for the loop."""
    return _helper_cpus


def place_helper(pid: int) -> None:
    """A helper process just started: onto the helpers' CPUs (nothing to do unless one was reserved)."""
    if _helper_cpus is not None:
        try:
            os.sched_setaffinity(pid, _helper_cpus)
        except OSError:  # it has ended already
            pass
