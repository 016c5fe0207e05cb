"""Run a suite preset: every configuration, its seeds in one program, results to disk.

Output goes to ``OUT/SUITE/`` (``OUT/SUITE/smoke/`` for the smoke preset, so a CI-sized
run never overwrites a real one): results.json, runs.csv, table.md and whatever figures
the suite's module writes. A run that is interrupted keeps its finished configurations in
a hidden partial file and the next run of the same suite, preset and seeds resumes.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax

from jaxplan.errors import UserError
from jaxplan.runner import report
from jaxplan.runner import results as res
from jaxplan.runner.api import Configuration, ConfigurationResult, SeedRun
from jaxplan.runner.provenance import now, provenance, segment
from jaxplan.runner.report import generic_table  # noqa: F401 (suite modules extend it)
from jaxplan.runner.seeds import run_seeds
from jaxplan.runner.suites import Preset, Suite
from jaxplan.runner.watchdog import IdleWatchdog, exit_idle, idle_limit


def default_cache_dir() -> Path:
    return Path(os.environ.get("JAXPLAN_CACHE", Path.home() / ".cache" / "jaxplan"))


def configuration_key(module: Any, cfg: Configuration) -> str:
    """The resume key of ``cfg``: its label and seeds with the options it runs with, as the
    suite module resolves them (``resume_options(cfg)``, e.g. a planner's own sub-tables
    applied) or else the preset's whole options table."""
    resolve = getattr(module, "resume_options", None)
    options = resolve(cfg) if callable(resolve) else cfg.options
    return res.configuration_key(cfg.label, {"seeds": list(cfg.seeds), "seed_batch": cfg.seed_batch, "options": options})


def output_dir(out: Path, suite: Suite, preset: str) -> Path:
    """OUT/SUITE, or OUT/SUITE/SUBFOLDER for a preset with one (the smoke preset: smoke/)."""
    p = suite.presets.get(preset)
    sub = p.subfolder if p is not None else ("smoke" if preset == "smoke" else "")
    return out / suite.name / sub if sub else out / suite.name


@dataclass
class Context:
    """The RunContext handed to a suite's run_configuration (see jaxplan.runner.api)."""

    out_dir: Path
    cache_dir: Path
    log: Callable[[str], None]
    fresh: bool = False
    segment: Mapping[str, Any] = field(default_factory=dict)

    def run_seeds(self, train: Callable[[Any], Any], seeds: Sequence[int], repeats: int = 1,
                  seed_batch: int | None = None) -> SeedRun:
        return run_seeds(train, seeds, repeats, seed_batch, report=self.progress)

    def progress(self, message: str) -> None:
        self.log(f"    {message}")


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _check_result(cfg: Configuration, result: Any) -> ConfigurationResult:
    if not isinstance(result, ConfigurationResult):
        raise TypeError(f"{cfg.label}: run_configuration must return a ConfigurationResult")
    if len(result.metrics) != len(cfg.seeds):
        raise TypeError(f"{cfg.label}: {len(result.metrics)} metric dicts for {len(cfg.seeds)} seeds")
    return result


def _not_finite(cfg: Configuration, metrics: Sequence[Mapping[str, float]]) -> dict[str, list[int]]:
    """metric -> the seeds of ``cfg`` whose value of it is NaN or infinite."""
    out: dict[str, list[int]] = {}
    for seed, m in zip(cfg.seeds, metrics):
        for name, v in m.items():
            if isinstance(v, (int, float)) and not math.isfinite(v):
                out.setdefault(name, []).append(int(seed))
    return out


def _short(metrics: Sequence[Mapping[str, float]]) -> str:
    names = list(metrics[0])[:3] if metrics else []
    parts = []
    for n in names:
        m, _ = res.mean_std([x[n] for x in metrics])
        parts.append(f"{n}={res.fmt(m, 3)}")
    return " ".join(parts)


def _idle_limit_here() -> float:
    """The idle watchdog's limit (``jaxplan.runner.watchdog``); 0 (off) unless every
    computation runs on the host CPU."""
    limit = idle_limit()
    return limit if jax.default_backend() == "cpu" else 0.0


RESULT_FILES = ("results.json", "runs.csv", "table.md", report.CURVES_FILE)


def check_writable(out_dir: Path) -> None:
    """UserError unless the run's result files can be written in ``out_dir`` (created if
    missing): found before the first configuration trains, not after the last."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        res.atomic_write_text(out_dir / ".write-check", "")
        (out_dir / ".write-check").unlink()
    except OSError as e:
        raise UserError(f"cannot write in output folder {out_dir}: {e.strerror or e}") from None
    for name in RESULT_FILES:
        if (out_dir / name).exists() and not (out_dir / name).is_file():
            raise UserError(f"cannot write {out_dir / name}: it exists and is not a file")


def run_segments(configs: Sequence[Configuration], done: Mapping[str, Mapping[str, Any]],
                 current: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The invocations that ran a result's configurations (``provenance.segment``, each with
    the labels it ran), in the order of their first configuration; the invocation writing the
    result is among them (with no labels when every configuration was resumed). Entries of
    partial files from before segments were kept count as one segment with no details."""
    out: list[tuple[dict[str, Any], list[str]]] = []
    for cfg in configs:
        seg = dict(done[cfg.label].get("segment") or {})
        for known, labels in out:
            if known == seg:
                labels.append(cfg.label)
                break
        else:
            out.append((seg, [cfg.label]))
    if not any(known == dict(current) for known, _ in out):
        out.append((dict(current), []))
    return [{**seg, "configurations": labels} for seg, labels in out]


def run_suite(
    suite: Suite,
    preset_name: str,
    out: Path,
    seeds: tuple[int, ...] | None = None,
    fresh: bool = False,
    cache_dir: Path | None = None,
    log: Callable[[str], None] = _stderr,
    argv: list[str] | None = None,
) -> Path:
    """Run every configuration of ``suite``'s preset; returns the results folder."""
    preset: Preset = suite.preset(preset_name)
    module = suite.module
    configs = suite.configurations(preset, seeds)
    validate = getattr(module, "validate_configuration", None)
    if callable(validate):  # bad option values fail before anything runs
        for cfg in configs:
            validate(cfg)
    watch_limit = _idle_limit_here()
    out_dir = output_dir(Path(out), suite, preset_name)
    check_writable(out_dir)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    prov = provenance(argv)
    this_segment = segment(prov)
    ctx = Context(out_dir=out_dir, cache_dir=cache, log=log, fresh=fresh, segment=this_segment)
    seeds_used = configs[0].seeds
    fp = res.fingerprint(preset_name, seeds_used)
    partial = res.PartialRun(out_dir, preset_name, fp, fresh=fresh, seeds=seeds_used)
    keys = {c.label: configuration_key(module, c) for c in configs}
    partial.keep_matching(keys)
    t_start = time.perf_counter()
    n = len(configs)
    resumed = sum(1 for c in configs if c.label in partial.done)
    width = preset.seed_batch or len(seeds_used)
    per_program = f" ({width} per program)" if width != len(seeds_used) else ""
    log(f"[{suite.name}/{preset_name}] {n} configurations x {len(seeds_used)} seeds{per_program} -> {out_dir}"
        + (f" (resuming: {resumed} already done)" if resumed else ""))
    with IdleWatchdog(watch_limit, exit_idle(f"{suite.name}/{preset_name}")) as watchdog:
        for i, cfg in enumerate(configs, 1):
            if cfg.label in partial.done:
                log(f"  ({i}/{n}) {cfg.label}: done earlier, skipped")
                continue
            log(f"  ({i}/{n}) {cfg.label} ...")
            watchdog.doing = cfg.label
            t0 = time.perf_counter()
            result = _check_result(cfg, module.run_configuration(cfg, ctx))
            wall = time.perf_counter() - t0
            entry = {
                "metrics": [dict(m) for m in result.metrics],
                "compile_seconds": float(result.compile_seconds),
                "run_seconds": float(result.run_seconds),
                "wall_seconds": wall,
                "extras": result.extras,
                "key": keys[cfg.label],
                "segment": this_segment,
            }
            diverged = _not_finite(cfg, result.metrics)
            if diverged:  # null in the file either way; this says which nulls were NaN, not "not measured"
                entry["not_finite"] = diverged
            partial.add(cfg.label, entry)
            log(f"  ({i}/{n}) {cfg.label}: compile {result.compile_seconds:.1f}s, run {result.run_seconds:.1f}s; "
                + _short(result.metrics))
            for name, seeds in diverged.items():
                log(f"    warning: {name} is not finite (NaN or infinite) for seed{'s' if len(seeds) > 1 else ''} "
                    f"{', '.join(map(str, seeds))}: a diverged run, kept as null and left out of the table's statistics")

    records: list[dict[str, Any]] = []
    extras: dict[str, Any] = {}
    compile_total = run_total = 0.0
    for cfg in configs:
        e = partial.done[cfg.label]
        compile_total += e["compile_seconds"]
        run_total += e["run_seconds"]
        if e.get("extras"):
            extras[cfg.label] = e["extras"]
        for seed, m in zip(cfg.seeds, e["metrics"]):
            record = {
                "algorithm": cfg.algorithm, "setting": cfg.setting, "variant": cfg.variant,
                "seed": int(seed), "metrics": m,
                "compile_seconds": e["compile_seconds"], "run_seconds": e["run_seconds"],
            }
            diverged = [name for name, ss in e.get("not_finite", {}).items() if int(seed) in ss]
            if diverged:
                record["not_finite"] = diverged
            records.append(record)
    prov.update({
        "finished": now(),
        "suite_file": str(suite.path.name),
        "preset_options": dict(preset.options),
        "seeds": list(seeds_used),
        "seed_batch": preset.seed_batch,
        "compile_seconds": compile_total,
        "run_seconds": run_total,
        "wall_seconds_this_invocation": time.perf_counter() - t_start,
        "configurations_resumed": resumed,
        "segments": run_segments(configs, partial.done, this_segment),
    })
    doc = {"suite": suite.name, "preset": preset_name, "provenance": prov, "records": records, "extras": extras}
    # what `jaxplan report` renders again from results.json alone
    report.write_figures(doc, suite, out_dir)
    res.atomic_write_texts({out_dir / "runs.csv": res.runs_csv(records), out_dir / "results.json": res.to_json(doc),
                            **report.rendered_files(doc, suite, out_dir)})
    partial.clear()
    log(f"[{suite.name}/{preset_name}] wrote {out_dir}/results.json, runs.csv, table.md "
        f"(compile {compile_total:.1f}s, run {run_total:.1f}s)")
    return out_dir
