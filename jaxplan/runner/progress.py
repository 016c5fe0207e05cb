"""Progress lines from inside a compiled training run.

A training run is one jitted program (``train(key, config)`` under ``vmap`` over seeds), so
the runner cannot print between its updates. While a sink is installed (``reporting``, which
``run_seeds`` enters when it is given one), ``update`` traces a host callback into the
update loop that fires after about ``REPORTS`` evenly spaced updates; with no sink nothing
is traced and the program is the one it would be without this module. The callback never
feeds back into the computation, so a run's numbers are the same with and without it.

Under ``vmap`` JAX runs a debug callback once per lane of the mapped axis, each with that
lane's values, so the sink gathers ``width`` values (the program's seeds) of an update
before it writes one line: the update, the environment steps so far and the mean over the
seeds of the value reported (the agents' running mean training return), over the finite
ones, with how many are not (a seed that diverged).
"""

from __future__ import annotations

import contextlib
import contextvars
import time
from typing import Callable, Iterator

import jax
import numpy as np

REPORTS = 10  # lines per run (at most)

_SINK: contextvars.ContextVar["_Gather | None"] = contextvars.ContextVar("jaxplan progress sink", default=None)


class _Gather:
    """Collects one value per lane for each reported update; writes a line when all
    ``width`` lanes of an update are in."""

    def __init__(self, write: Callable[[str], None], width: int):
        self.write, self.width = write, width
        self.pending: dict[int, list[float]] = {}
        self.start = time.perf_counter()

    def __call__(self, index: np.ndarray, value: np.ndarray, *, total: int, steps_per_update: int, name: str) -> None:
        i = int(index)
        values = self.pending.setdefault(i, [])
        values.append(float(value))
        if len(values) < self.width:
            return
        del self.pending[i]
        done = i + 1
        finite = [v for v in values if np.isfinite(v)]
        value_text = f"{np.mean(finite):.4g} (mean of {len(finite)})" if finite else "not finite"
        if len(finite) < self.width:  # a diverged seed, said at once rather than after the run
            value_text += f"; {self.width - len(finite)} of {self.width} seeds not finite (diverged)"
        self.write(f"update {done}/{total} ({done * steps_per_update:,} of {total * steps_per_update:,} steps, "
                   f"{100 * done // total}%): {name} {value_text}, "
                   f"{time.perf_counter() - self.start:.0f} s since the program started compiling")


@contextlib.contextmanager
def reporting(write: Callable[[str], None], width: int) -> Iterator[None]:
    """Within: training programs traced write progress lines through ``write``; ``width``
    is the number of vmapped seeds the program runs (lanes per reported update)."""
    token = _SINK.set(_Gather(write, width))
    try:
        yield
    finally:
        _SINK.reset(token)


def update(index: jax.Array, total: int, steps_per_update: int, value: jax.Array, name: str) -> None:
    """Trace-time hook in a scan over ``total`` updates: report ``value`` (a scalar per run)
    after update ``index`` (0-based, not batched) when it is one of the ``REPORTS`` evenly
    spaced ones; nothing when no sink is installed."""
    sink = _SINK.get()
    if sink is None or total < 1:
        return
    every = max(1, -(-total // REPORTS))
    emit = lambda i, v: sink(i, v, total=total, steps_per_update=steps_per_update, name=name)
    due = ((index + 1) % every == 0) | (index + 1 == total)
    jax.lax.cond(due, lambda: jax.debug.callback(emit, index, value), lambda: None)
