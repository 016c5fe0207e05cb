"""Stop a sweep whose process has stopped using the CPU, instead of letting it sleep forever.

On the CPU backend a configuration that makes progress keeps the CPU busy (compiling,
running, writing). A process that uses almost no CPU for minutes is deadlocked: with
jaxlib 0.10.2, batched LAPACK Cholesky factorisations can leave every thread of XLA:CPU's
intra-op pool waiting for work it queued on that same pool (results/env-speed/NOTES.md,
"Known hang on small CPUs"). The watchdog then prints one line saying which configuration stopped and exits
with status ``EXIT_IDLE``; finished configurations are already in the partial file, so
rerunning the command resumes after them. It is off on accelerators, where the host
legitimately waits while the device computes.

``JAXPLAN_IDLE_LIMIT`` sets the idle seconds that count as a deadlock (default 600;
0 turns the watchdog off).
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from typing import Callable, Optional

from jaxplan.errors import UserError

IDLE_LIMIT_ENV = "JAXPLAN_IDLE_LIMIT"
DEFAULT_IDLE_LIMIT_S = 600.0
EXIT_IDLE = 3
# A poll interval counts as busy when the process used at least this share of one core.
BUSY_CPU_SHARE = 0.02
# A poll that comes this many poll periods late means the watchdog's own thread did not
# run: the whole process was stopped (Ctrl-Z, SIGSTOP) or the machine suspended. A
# deadlocked process still polls on time, so such a gap is not idleness; it counts as busy.
STOPPED_POLLS = 3.0


def idle_limit() -> float:
    """Seconds of idleness that stop a run (``JAXPLAN_IDLE_LIMIT``; 0 = never)."""
    text = os.environ.get(IDLE_LIMIT_ENV)
    if text is None or not text.strip():
        return DEFAULT_IDLE_LIMIT_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise UserError(f"{IDLE_LIMIT_ENV} must be a number of seconds >= 0 (0 turns the idle watchdog off), "
                        f"got {text!r}")
    return value


class IdleWatchdog:
    """A daemon thread that calls ``on_idle(doing, cpu_seconds, idle_seconds)`` once the
    process has used less than ``BUSY_CPU_SHARE`` of a core in every poll for ``limit_s``
    seconds (the CPU seconds and wall seconds since the last busy poll). ``doing`` is the
    ``doing`` attribute at that moment: the caller sets it to what is running (the CLI: the
    configuration's label).

    ``time.process_time`` sums the CPU time of all the process' threads (XLA's pools
    included), so compiling or running on any thread counts as progress."""

    def __init__(self, limit_s: float, on_idle: Callable[[str, float, float], None], poll_s: Optional[float] = None):
        self.limit_s = float(limit_s)
        self.poll_s = float(poll_s) if poll_s is not None else min(30.0, max(0.2, self.limit_s / 10))
        self.on_idle = on_idle
        self.doing = ""
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def __enter__(self) -> "IdleWatchdog":
        if self.limit_s > 0:
            self._thread = threading.Thread(target=self._watch, name="jaxplan-idle-watchdog", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _watch(self) -> None:
        cpu = idle_cpu = time.process_time()
        wall = busy_at = time.monotonic()
        while not self._stop.wait(self.poll_s):
            cpu_now, wall_now = time.process_time(), time.monotonic()
            stopped = wall_now - wall > STOPPED_POLLS * self.poll_s
            if stopped or cpu_now - cpu >= BUSY_CPU_SHARE * (wall_now - wall):
                busy_at, idle_cpu = wall_now, cpu_now
            cpu, wall = cpu_now, wall_now
            if wall_now - busy_at >= self.limit_s:
                self.on_idle(self.doing, cpu_now - idle_cpu, wall_now - busy_at)
                return


def exit_idle(where: str) -> Callable[[str, float, float], None]:
    """``on_idle`` for the CLI: one line on stderr naming ``where`` and what was running,
    then exit ``EXIT_IDLE`` at once (``os._exit``: a deadlocked pool would also block a
    normal interpreter shutdown)."""

    def on_idle(doing: str, cpu_s: float, idle_s: float) -> None:
        print(f"jaxplan: error: no progress in {where} {doing}: {cpu_s:.1f} s of CPU in the last {idle_s:.0f} s, so the "
              f"process looks deadlocked (results/env-speed/NOTES.md, \"Known hang on small CPUs\"); finished configurations are kept, "
              f"rerun the same command to resume, or set {IDLE_LIMIT_ENV}=0 to wait regardless", file=sys.stderr,
              flush=True)
        os._exit(EXIT_IDLE)

    return on_idle
