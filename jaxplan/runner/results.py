"""Result files of one suite run: results.json, runs.csv, table.md, written atomically.

results.json::

    {"suite", "preset", "provenance": {"git_commit", "versions", "device",
     "compile_seconds", "run_seconds", ...},
     "records": [{"algorithm", "setting", "variant", "seed", "metrics": {name: number},
                  "compile_seconds", "run_seconds", "not_finite"?: [name]}, ...],
     (a metric is null where it does not apply or where it ended NaN or infinite; the
     record's "not_finite", present only then, names the latter: a diverged seed)
     "extras": {label: ...}}

While a sweep runs, finished configurations are appended to a partial file
(``.partial-PRESET.json``) so that an interrupted run resumes without redoing them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from jaxplan.errors import UserError

FORMAT_VERSION = 2  # 2: partial runs keyed per configuration


def atomic_write_texts(files: Mapping[Path, str]) -> None:
    """Replace one or several files together: every one is written to a temporary file in
    its folder first, and only when all are written are they renamed into place (a failure
    before that leaves every old file as it was, and no temporary file)."""
    temps: list[tuple[str, Path]] = []
    try:
        for path, text in files.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            temps.append((tmp, path))
            with os.fdopen(fd, "wb") as f:
                f.write(text.encode())
                f.flush()
                os.fsync(f.fileno())
        for tmp, path in temps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in temps:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """One file, never half written (``atomic_write_texts``)."""
    atomic_write_texts({path: text})


def _clean(x: Any) -> Any:
    """JSON-safe numbers: NaN/inf become None; NumPy scalars become Python numbers."""
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "tolist"):
        return _clean(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def to_json(obj: Any) -> str:
    return json.dumps(_clean(obj), indent=1, sort_keys=False) + "\n"


def fingerprint(preset: str, seeds: Sequence[int]) -> str:
    """Identifies the sweep a partial run belongs to (format, preset, seeds)."""
    h = hashlib.sha256()
    h.update(f"{FORMAT_VERSION}|{preset}|{list(seeds)}".encode())
    return h.hexdigest()[:16]


def configuration_key(label: str, options: Mapping[str, Any]) -> str:
    """Identifies what one configuration computes: its label and the options it runs with.
    A finished configuration is resumed only under the same key, so editing one planner's
    options in a suite file redoes that planner's configurations and no others."""
    text = json.dumps({"label": label, "options": options}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _partial_shape_ok(data: Any) -> bool:
    """Whether ``data`` has the shape ``PartialRun.add`` writes."""
    if not isinstance(data, dict) or not isinstance(data.get("fingerprint"), str):
        return False
    confs = data.get("configurations")
    return isinstance(confs, dict) and all(
        isinstance(e, dict) and isinstance(e.get("metrics"), list) and all(isinstance(m, dict) for m in e["metrics"])
        and isinstance(e.get("compile_seconds"), (int, float)) and isinstance(e.get("run_seconds"), (int, float))
        for e in confs.values())


class PartialRun:
    """Finished configurations of an interrupted sweep, kept beside the results; each entry
    carries its ``configuration_key``."""

    def __init__(self, out_dir: Path, preset: str, fp: str, fresh: bool = False, seeds: Sequence[int] = ()):
        """``fresh``: forget (and remove) what an earlier sweep left. A file left by another
        sweep of the preset (another fingerprint: other seeds) is a UserError unless
        ``fresh``: this sweep's first finished configuration would replace it, losing that
        sweep's finished work. ``seeds`` (this sweep's) are written beside the entries so
        that the error can name them."""
        self.path = out_dir / f".partial-{preset}.json"
        self.fp = fp
        self.seeds = [int(s) for s in seeds]
        self.done: dict[str, dict[str, Any]] = {}
        if fresh:
            self.clear()
        elif self.path.exists():
            try:
                data = json.loads(self.path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                data = None
            if not _partial_shape_ok(data):
                raise UserError(f"partial results file {self.path} is not one this runner wrote (unreadable or of "
                                "another shape); remove it, or rerun with --fresh to start the sweep over")
            if data.get("fingerprint") == fp:
                self.done = data["configurations"]
            elif data["configurations"]:
                theirs = data.get("seeds")
                named = f" (seeds {', '.join(str(x) for x in theirs)})" if isinstance(theirs, list) and theirs else ""
                raise UserError(f"{self.path} holds {len(data['configurations'])} finished configurations of another "
                                f"sweep of preset {preset!r} (other seeds{named}, or an older file format); run it with "
                                "those seeds to resume it, or with --fresh to discard it")

    def keep_matching(self, keys: Mapping[str, str]) -> None:
        """Forget finished configurations whose key differs from ``keys[label]`` (or that
        the sweep no longer has)."""
        self.done = {label: e for label, e in self.done.items() if e.get("key") == keys.get(label)}

    def add(self, label: str, entry: Mapping[str, Any]) -> None:
        self.done[label] = dict(entry)
        atomic_write_text(self.path, to_json({"fingerprint": self.fp, "seeds": self.seeds, "configurations": self.done}))

    def clear(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def runs_csv(records: Iterable[Mapping[str, Any]]) -> str:
    records = list(records)
    metric_names: list[str] = []
    for r in records:
        for k in r["metrics"]:
            if k not in metric_names:
                metric_names.append(k)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["algorithm", "setting", "variant", "seed", *metric_names, "compile_seconds", "run_seconds"])
    for r in records:
        w.writerow([
            r["algorithm"], r["setting"], r["variant"], r["seed"],
            *[r["metrics"].get(m, "") for m in metric_names],
            f"{r['compile_seconds']:.3f}", f"{r['run_seconds']:.3f}",
        ])
    return buf.getvalue()


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return float("nan"), float("nan")
    m = sum(vals) / len(vals)
    s = math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals)) if len(vals) > 1 else 0.0
    return m, s


def fmt(x: float, digits: int) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    if abs(x) >= 1e5:
        return f"{x:.3g}"
    return f"{x:.{digits}f}"
