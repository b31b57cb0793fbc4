"""Threads of torch and of the C++/OpenMP cores (config key ``num_threads``), and the OpenMP runtime's
wait policy.

Two things make a shared machine slow far beyond its share of the cores (issue 18: a 10-30x slowdown
with one other busy process on 2 cores):

- **Spinning.** After every parallel region GNU OpenMP's idle threads spin for ``GOMP_SPINCOUNT``
  pause instructions (default 300000, milliseconds on recent cores) before they sleep, and LLVM's
  for ``KMP_BLOCKTIME`` (200 ms). On a loaded machine the spinning threads take the cores from the
  threads that have work. :func:`set_openmp_defaults` (:mod:`h2g_points._openmp`, run when
  ``h2g_points`` is imported, before torch loads the runtime, which reads these variables once) bounds
  the spin to about 1000 pauses (tens of microseconds: back-to-back regions still find their threads
  awake) unless the user set ``OMP_WAIT_POLICY``, ``GOMP_SPINCOUNT`` or ``KMP_BLOCKTIME``. A program
  that imports torch before h2g_points keeps the runtime's defaults.
- **Waiting for a descheduled thread.** A parallel region ends when its slowest thread does; with
  one core taken by another process, the thread that shares it runs half the time and every region
  waits for it. With ``num_threads: 0`` (the default) the thread count follows the cores that other
  processes leave free (:func:`free_cores`: their CPU time in ``/proc/stat`` over the last seconds,
  or the load average), at the start of every stage and every few seconds of the training loops
  (:class:`ThreadGovernor`); ``num_threads: N`` fixes it.
"""

from __future__ import annotations

import os
import time

from h2g_points._openmp import OPENMP_DEFAULTS, set_openmp_defaults

GOVERNOR_INTERVAL_S = 5.0  # how often a training loop re-reads the free cores

__all__ = [
    "OPENMP_DEFAULTS",
    "ThreadGovernor",
    "apply_num_threads",
    "auto_threads",
    "available_cores",
    "free_cores",
    "set_openmp_defaults",
]


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def _proc_stat_busy() -> tuple[float, float] | None:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat (Linux)."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    ticks = [float(x) for x in fields[1:]]
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0.0)  # idle + iowait
    total = sum(ticks[:8])  # user nice system idle iowait irq softirq steal (guest is inside user)
    return (total - idle) / hz, total / hz


class _CpuSampler:
    """The CPU time other processes used between two calls, in cores (busy machine minus this process)."""

    def __init__(self):
        self.last = self._sample()
        self.free: float | None = None

    @staticmethod
    def _sample():
        machine = _proc_stat_busy()
        if machine is None:
            return None
        t = os.times()
        own = t.user + t.system  # this process (children that finished are not "other work" either)
        own += t.children_user + t.children_system
        return time.monotonic(), machine[0], own

    def others(self) -> float | None:
        now = self._sample()
        if now is None or self.last is None or now[0] - self.last[0] < 0.2:
            return None
        prev, self.last = self.last, now
        wall = now[0] - prev[0]
        return max(0.0, (now[1] - prev[1]) - (now[2] - prev[2])) / wall


_SAMPLER: _CpuSampler | None = None


FIRST_WINDOW_S = 0.3  # the first look at the machine: its CPU use over this long


def free_cores() -> float:
    """Cores left free by other processes: the available cores minus the CPU time the rest of the
    machine used since the last call (the first call watches it for ``FIRST_WINDOW_S``), or minus the
    1-minute load average where ``/proc/stat`` is missing (not Linux)."""
    global _SAMPLER
    n = available_cores()
    if _SAMPLER is None:
        _SAMPLER = _CpuSampler()
        if _SAMPLER.last is not None:
            time.sleep(FIRST_WINDOW_S)
    others = _SAMPLER.others()
    if others is None and _SAMPLER.last is None:
        try:
            others = os.getloadavg()[0]
        except (AttributeError, OSError):  # pragma: no cover
            return float(n)
    if others is None:  # called again within 0.2 s: keep the last answer
        return _SAMPLER.free if _SAMPLER.free is not None else float(n)
    _SAMPLER.free = max(0.0, n - others)
    return _SAMPLER.free


def auto_threads() -> int:
    """The thread count for the cores other processes leave free: ``round(free_cores())`` in [1, cores]."""
    n = available_cores()
    return int(min(n, max(1, round(free_cores()))))


_NOTED: list[int] = []  # the last thread count a note announced


def _set_torch_threads(n: int, auto: bool, now: bool = False) -> None:
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    cores = available_cores()
    if auto and n < cores and _NOTED[-1:] != [n]:
        from h2g_points.utils.log import note, note_later

        # at a stage's start the note waits for its first output (an input error stays one line)
        (note if now else note_later)(
            f"{cores - n} of {cores} cores busy with other work: {n} thread{'s' if n > 1 else ''} "
            "(re-checked every few seconds; --set num_threads=N fixes the count)"
        )
    if auto:
        _NOTED[:] = [n]


def apply_num_threads(cfg) -> int:
    """Set torch's (and so the C++ cores') thread count: ``cfg.num_threads`` when it is > 0, else
    :func:`auto_threads`. Returns the count.

    Every pipeline entry point calls this (the CLI verbs and the library functions they run), so that
    ``num_threads`` holds whether the pipeline is driven from the command line or from Python."""
    n = int(getattr(cfg, "num_threads", 0) or 0)
    auto = n <= 0
    if auto:
        n = auto_threads()
    _set_torch_threads(n, auto)
    return n


class ThreadGovernor:
    """Re-chooses the thread count every ``interval`` seconds of a loop when ``num_threads`` is 0.

    ``tick()`` is called once per iteration and costs a clock read between the checks."""

    def __init__(self, cfg, interval: float = GOVERNOR_INTERVAL_S):
        self.auto = int(getattr(cfg, "num_threads", 0) or 0) <= 0
        self.interval = interval
        self.next = time.monotonic() + interval
        self.changes = 0

    def tick(self) -> None:
        if not self.auto:
            return
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + self.interval
        import torch

        n = auto_threads()
        if torch.get_num_threads() != n:
            _set_torch_threads(n, True, now=True)
            self.changes += 1
