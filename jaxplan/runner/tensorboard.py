"""Learning curves as TensorBoard event files (``jaxplan bench|report ... --tensorboard DIR``).

The points are curves.csv's (``jaxplan.runner.report.curve_records``): one TensorBoard run
per configuration and seed, ``DIR/SUITE/PRESET/ALGORITHM/SETTING/VARIANT/seed-N``, one
scalar tag per metric at its step, so TensorBoard's run filter picks algorithms, settings
or seeds apart. Written with tensorboardX (in the pinned set); an existing run folder gets
new event files beside its old ones, as TensorBoard expects of a rerun.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from jaxplan.errors import UserError
from jaxplan.runner.report import curve_records


def check_log_dir(log_dir: str | Path) -> Path:
    """The folder, or a one-line error when it exists and is not a folder."""
    path = Path(log_dir)
    if path.exists() and not path.is_dir():
        raise UserError(f"--tensorboard {path} exists and is not a folder")
    return path


def write_tensorboard(doc: Mapping[str, Any], suite: Any, log_dir: str | Path) -> tuple[int, int]:
    """Write a results document's curves under ``log_dir``; returns (runs, scalars)."""
    from tensorboardX import SummaryWriter

    root = check_log_dir(log_dir)
    writers: dict[tuple, Any] = {}
    scalars = 0
    try:
        for suite_name, algorithm, setting, variant, seed, step, metric, value in curve_records(doc, suite):
            key = (algorithm, setting, variant, seed)
            if key not in writers:
                run = root / suite_name / doc["preset"] / algorithm / setting / variant / f"seed-{seed}"
                writers[key] = SummaryWriter(logdir=str(run))
            writers[key].add_scalar(metric, float(value), int(step))
            scalars += 1
    finally:
        for w in writers.values():
            w.close()
    return len(writers), scalars


__all__ = ["check_log_dir", "write_tensorboard"]
