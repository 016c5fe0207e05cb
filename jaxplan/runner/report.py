"""table.md and the figures of a suite run, rendered from its results.json alone; the
comparison of two runs of one suite.

``render`` is what ``jaxplan bench`` writes after a run and what ``jaxplan report FOLDER``
rewrites from a committed results.json without running anything; ``compare`` is
``jaxplan report A B``. Statistics: ``jaxplan.runner.stats`` (mean, IQM, stratified
bootstrap intervals, probability of improvement, performance profiles).

A suite's ``[table]`` may set ``intervals = false`` (timings: the table keeps mean +- std
and no comparison or profile) and ``better = "higher" | "lower"`` (the table metric's
direction; default: ``METRIC_BETTER`` by metric name, else higher).
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import math
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from jaxplan.errors import UserError
from jaxplan.runner import results as res
from jaxplan.runner import stats

# The thesis' own methods and the baselines it compares them with (thesis: CALVIN against
# VIN and GPPN, ch. calvin; SOAP against PPO, PPOC, PPOEM, PPO-LSTM and DAC, ch. ppoem).
THESIS_METHODS: dict[str, tuple[str, ...]] = {
    "calvin": ("vin", "gppn"),
    "soap": ("ppo", "ppoc", "ppoem", "ppo-lstm", "dac"),
}
LABELS = {"calvin": "CALVIN", "vin": "VIN", "gppn": "GPPN", "a2c": "A2C", "ppo": "PPO", "ppoc": "PPOC", "soap": "SOAP",
          "ppoem": "PPOEM", "ppo-lstm": "PPO-LSTM", "dac": "DAC"}
METRIC_BETTER = {"collision_share": "lower", "val_loss": "lower", "loss": "lower"}
PROFILE_FILE = "performance_profile.png"


def label(algorithm: str) -> str:
    return LABELS.get(algorithm, algorithm)


def intervals_on(suite: Any) -> bool:
    return bool(suite.table.get("intervals", True))


def table_metric(records: Sequence[Mapping[str, Any]], suite: Any) -> str | None:
    names = metric_names(records)
    metric = suite.table.get("metric")
    return metric if metric in names else (names[0] if names else None)


def metric_names(records: Sequence[Mapping[str, Any]]) -> list[str]:
    names: list[str] = []
    for r in records:
        for k in r["metrics"]:
            if k not in names:
                names.append(k)
    return names


def higher_is_better(suite: Any, metric: str | None) -> bool:
    better = suite.table.get("better", METRIC_BETTER.get(metric or "", "higher"))
    return better != "lower"


def values(rs: Sequence[Mapping[str, Any]], metric: str) -> list[float]:
    return [float(v) for r in rs if (v := r["metrics"].get(metric)) is not None and math.isfinite(float(v))]


def not_finite(rs: Sequence[Mapping[str, Any]], metric: str) -> int:
    """How many of ``rs`` ended with ``metric`` NaN or infinite (their ``not_finite``; the
    value itself is null in results.json, as where a metric does not apply): seeds that
    diverged, which ``values`` leaves out."""
    return sum(1 for r in rs if metric in r.get("not_finite", ()))


NOT_FINITE_NOTE = ("A seeds cell \"n (k not finite)\" counts k seeds whose {metric} ended NaN or infinite (a "
                   "diverged run, null in results.json): the row's {metric} statistics are over the other "
                   "n - k seeds.")


def groups(records: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str], list[Mapping[str, Any]]]:
    """(setting, algorithm, variant) -> records, in record order."""
    out: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        out.setdefault((r["setting"], r["algorithm"], r["variant"]), []).append(r)
    return out


def interval_text(lo: float, hi: float, n: int, scale: float, digits: int) -> str:
    """"[lo, hi]", with a * where fewer than stats.FEW_SEEDS runs make it wide; "-" for one run."""
    if n < 2 or not (math.isfinite(lo) and math.isfinite(hi)):
        return "-"
    star = "*" if n < stats.FEW_SEEDS else ""
    return f"[{res.fmt(lo * scale, digits)}, {res.fmt(hi * scale, digits)}]{star}"


INTERVALS_NOTE = (
    f"Measured, over the seeds of this run (see results.json for provenance): the mean, the IQM "
    f"(interquartile mean: the mean of the middle 50% of seeds) and a {stats.CONFIDENCE:.0%} bootstrap "
    f"interval of the mean (seeds resampled with replacement, {stats.REPS:,} times, percentile "
    f"interval; seeded, so the same results.json gives the same interval). * marks an interval from "
    f"fewer than {stats.FEW_SEEDS} seeds: from so few it is wide and still too optimistic to read as "
    f"{stats.CONFIDENCE:.0%}; a single seed has none. Other metrics: mean +- std. Published: the "
    f"thesis' number where it has one; it is not a measurement of this code."
)


def _plain(x: Any) -> Any:
    return json.loads(json.dumps(x))


def preset_lines(records: Sequence[Mapping[str, Any]], suite: Any, preset: str,
                 ran_options: Mapping[str, Any] | None = None) -> list[str]:
    """The table's line on its preset: the suite file's description while the preset still
    runs the records' configurations with the options the run used (``ran_options``, from
    its provenance; not compared when None); otherwise what the records themselves say was
    run, and each option whose value differs from the suite file's preset (set on the
    command line, or changed in the file since): a table describes its run, not the preset."""
    p = suite.presets.get(preset)
    ran = sorted({(r["algorithm"], r["setting"], r["variant"]) for r in records})
    differing = {} if ran_options is None or p is None else _differing_options(ran_options, p.options)
    if p is not None and p.description and ran == sorted(set(p.configurations)) and not differing:
        return [f"Preset `{preset}`: {p.description}.", ""]
    if p is None:
        return []
    seeds = sorted({int(r["seed"]) for r in records})
    names = lambda i: ", ".join(dict.fromkeys(c[i] for c in ran))
    what = f"Preset `{preset}` as this run ran it: {names(0)} on {names(1)} ({names(2)}), seeds {', '.join(map(str, seeds))}"
    if differing:
        shown = lambda x: "unset" if x is _UNSET else json.dumps(x)
        options = "; ".join(f"{k} = {shown(v)} (the preset: {shown(w)})" for k, (v, w) in differing.items())
        return [f"{what}; options that differ from the suite file's `{preset}` preset: {options}. "
                "results.json holds every option this run used.", ""]
    if ran != sorted(set(p.configurations)):
        return [f"{what}; the suite file's `{preset}` preset runs other configurations, and results.json "
                "holds the options this run used.", ""]
    return [f"{what}.", ""]  # the preset as it stands, which has no description


_UNSET = object()


def _differing_options(ran: Mapping[str, Any], preset: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """{option: (the run's value, the preset's value; _UNSET where one has none)} for each
    option where the two differ: the run's options in their order, then those only the
    preset now has."""
    ran, preset = _plain(dict(ran)), _plain(dict(preset))
    keys = [*ran, *(k for k in preset if k not in ran)]
    pairs = {k: (ran.get(k, _UNSET), preset.get(k, _UNSET)) for k in keys}
    return {k: (v, w) for k, (v, w) in pairs.items() if v != w}


def generic_table(records: list[dict[str, Any]], suite: Any, preset: str,
                  ran_options: Mapping[str, Any] | None = None) -> str:
    """One row per (setting, algorithm, variant): the table metric (mean, IQM and the
    interval of the mean over seeds, or mean +- std where ``[table] intervals = false``)
    beside the published number, then the other metrics; then the probability that the
    thesis' method beats each baseline."""
    table = suite.table
    metric = table_metric(records, suite)
    scale = float(table.get("scale", 1.0))
    unit = str(table.get("unit", ""))
    digits = int(table.get("digits", 2 if scale == 1.0 else 1))
    with_intervals = intervals_on(suite)
    others = [n for n in metric_names(records) if n != metric]
    show_published = bool(suite.published)
    name = f"{metric}{f' ({unit})' if unit else ''}"
    head = ["setting", "algorithm", "variant", "seeds"]
    head += [f"{name} mean", "IQM", f"{stats.CONFIDENCE:.0%} CI of the mean"] if with_intervals else [f"{name} measured"]
    head += (["published"] if show_published else []) + others
    note = INTERVALS_NOTE if with_intervals else (
        "Measured: mean +- std over seeds, from this run (see results.json for provenance). "
        "Published: the thesis' number where it has one; it is not a measurement of this code.")
    lines = [
        f"# {suite.name} ({preset} preset)",
        "",
        suite.description,
        "",
        *preset_lines(records, suite, preset, ran_options),
        note,
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    diverged = False
    for (setting, algorithm, variant), rs in groups(records).items():
        vals = values(rs, metric) if metric else []
        spread = len(rs) > 1  # a std over one seed says nothing
        lost = not_finite(rs, metric) if metric else 0
        diverged = diverged or lost > 0
        row = [setting, algorithm, variant, str(len(rs)) + (f" ({lost} not finite)" if lost else "")]
        if with_intervals:
            m, lo, hi = stats.interval([vals])
            q = stats.iqm(vals) if vals else math.nan
            row += [res.fmt(m * scale, digits), res.fmt(q * scale, digits), interval_text(lo, hi, len(vals), scale, digits)]
        else:
            m, s = res.mean_std(vals)
            row.append(res.fmt(m * scale, digits) + (f" +- {res.fmt(s * scale, digits)}" if spread else ""))
        if show_published:
            pub = suite.published_value(algorithm, setting, variant)
            row.append(res.fmt(pub * scale, digits) if pub is not None else "-")
        for n in others:
            mo, so = res.mean_std([r["metrics"].get(n) for r in rs])
            row.append(res.fmt(mo, 3) + (f" +- {res.fmt(so, 3)}" if spread else ""))
        lines.append("| " + " | ".join(row) + " |")
    if diverged:
        lines += ["", NOT_FINITE_NOTE.format(metric=metric)]
    text = "\n".join(lines) + "\n"
    if with_intervals and metric:
        text += improvement_section(records, suite, metric)
    return text


def improvement_section(records: Sequence[Mapping[str, Any]], suite: Any, metric: str) -> str:
    """P(method better than baseline) over the tasks (setting, variant) both ran, for the
    thesis' methods in ``records``; "" if there is no such pair."""
    by = groups(records)
    higher = higher_is_better(suite, metric)
    rows = []
    for method, baselines in THESIS_METHODS.items():
        for base in baselines:
            tasks = [(s, v) for (s, a, v) in by if a == method and (s, base, v) in by]
            if not tasks:
                continue
            xs = [values(by[(s, method, v)], metric) for s, v in tasks]
            ys = [values(by[(s, base, v)], metric) for s, v in tasks]
            if not higher:
                xs, ys = [[-x for x in t] for t in xs], [[-y for y in t] for t in ys]
            p, lo, hi = stats.probability_of_improvement_interval(xs, ys)
            n = min(min(len(t) for t in xs), min(len(t) for t in ys))
            rows.append(f"| {label(method)} > {label(base)} | {len(tasks)} | "
                        f"{sum(map(len, xs))} / {sum(map(len, ys))} | {res.fmt(p, 2)} | "
                        f"{interval_text(lo, hi, n, 1.0, 2)} |")
    if not rows:
        return ""
    direction = "higher" if higher else "lower"
    return "\n".join([
        "",
        "## Probability of improvement",
        "",
        f"P(A > B): the probability that a run (seed) of A scores a {direction} {metric} than a run of B",
        "on the same task (setting and variant), ties counted 1/2, averaged over the tasks both ran",
        f"(Mann-Whitney U / (m n)); {stats.CONFIDENCE:.0%} interval: both sides' seeds resampled independently",
        "within each task. 0.5 is a draw; an interval that contains 0.5 does not tell them apart.",
        "",
        "| comparison | tasks | runs A / B | P(A > B) | " + f"{stats.CONFIDENCE:.0%} CI |",
        "|---|---|---|---|---|",
        *rows,
    ]) + "\n"


def default_profile_scores(records: Sequence[Mapping[str, Any]], suite: Any) -> tuple[dict[str, list[list[float]]], str]:
    """Per algorithm, the table metric's per-seed scores of each task (setting/variant), scaled."""
    metric = table_metric(records, suite)
    scale = float(suite.table.get("scale", 1.0))
    unit = str(suite.table.get("unit", ""))
    out: dict[str, dict[tuple[str, str], list[float]]] = {}
    for (s, a, v), rs in groups(records).items():
        out.setdefault(a, {})[(s, v)] = [x * scale for x in values(rs, metric)] if metric else []
    return {a: list(t.values()) for a, t in out.items()}, f"{metric}{f' ({unit})' if unit else ''}"


def write_profile(path: Path, scores: Mapping[str, Sequence[Sequence[float]]], xlabel: str, title: str) -> bool:
    """Performance profile (fraction of runs scoring above tau) per algorithm with its
    bootstrap band; False (nothing written) without scores."""
    pooled = [x for tasks in scores.values() for t in tasks for x in t]
    if not pooled:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo_x, hi_x = min(pooled), max(pooled)
    pad = 0.02 * (hi_x - lo_x or 1.0)
    taus = np.linspace(lo_x - pad, hi_x + pad, 101)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for algorithm, tasks in scores.items():
        frac, lo, hi = stats.performance_profile(tasks, taus)
        line, = ax.plot(taus, frac, label=label(algorithm), lw=1.5)
        ax.fill_between(taus, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel(xlabel + r" $\tau$")
    ax.set_ylabel(r"fraction of runs with score > $\tau$")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _options(doc: Mapping[str, Any], suite: Any) -> dict[str, Any]:
    prov = doc.get("provenance", {})
    if isinstance(prov.get("preset_options"), Mapping):
        return dict(prov["preset_options"])
    p = suite.presets.get(doc["preset"])
    return dict(p.options) if p is not None else {}


def format_table(doc: Mapping[str, Any], suite: Any) -> str:
    """The suite module's ``format_table(records, suite, preset[, ran_options])`` or
    ``generic_table``; ``ran_options``: the preset options the run recorded."""
    records = list(doc["records"])
    ran = _options(doc, suite)  # the suite file's own when the run recorded none: nothing to compare
    formatter = getattr(suite.module, "format_table", None)
    if not callable(formatter):
        return generic_table(records, suite, doc["preset"], ran)
    if "ran_options" in inspect.signature(formatter).parameters:
        return formatter(records, suite, doc["preset"], ran_options=ran)
    return formatter(records, suite, doc["preset"])


def write_figures(doc: Mapping[str, Any], suite: Any, out_dir: Path) -> None:
    """The suite module's figures (``write_artifacts``) and, for learning results (the
    generic table, or a module with ``profile_scores(records, suite) -> ({algorithm: [task
    scores]}, x label)``), the performance profile."""
    records, extras = list(doc["records"]), dict(doc.get("extras") or {})
    module = suite.module
    writer = getattr(module, "write_artifacts", None)
    if callable(writer):
        # write_artifacts(records, out_dir, preset_name, options[, extras])
        takes_extras = len(inspect.signature(writer).parameters) >= 5
        args = (records, out_dir, doc["preset"], _options(doc, suite)) + ((extras,) if takes_extras else ())
        writer(*args)
    scorer = getattr(module, "profile_scores", None)
    # a module with its own table and no profile scores (the speed suites) reports no profile
    if intervals_on(suite) and (callable(scorer) or not callable(getattr(module, "format_table", None))):
        scores, xlabel = scorer(records, suite) if callable(scorer) else default_profile_scores(records, suite)
        n = {len(t) for ts in scores.values() for t in ts}
        seeds = f"{min(n)}-{max(n)}" if len(n) > 1 else str(next(iter(n), 0))
        write_profile(out_dir / PROFILE_FILE, scores, xlabel,
                      f"{suite.name} ({doc['preset']}): performance profile, {seeds} seeds per task, "
                      f"{stats.CONFIDENCE:.0%} bootstrap band")


CURVES_FILE = "curves.csv"
CURVE_COLUMNS = ("suite", "algorithm", "setting", "variant", "seed", "step", "metric", "value")


def curve_records(doc: Mapping[str, Any], suite: Any) -> Iterator[tuple]:
    """The learning curves of a run, one ``CURVE_COLUMNS`` tuple per point, from the suite
    module's ``curve_rows(extras of one configuration, its seeds) -> (seed, step, metric,
    value) rows``; nothing for a suite without curves."""
    rows_of = getattr(suite.module, "curve_rows", None)
    if not callable(rows_of):
        return
    seeds: dict[str, list[int]] = {}
    for r in doc["records"]:
        seeds.setdefault(f"{r['algorithm']}/{r['setting']}/{r['variant']}", []).append(r["seed"])
    for label, extra in (doc.get("extras") or {}).items():
        algorithm, setting, variant = label.split("/")
        for seed, step, metric, value in rows_of(extra, seeds.get(label, [])):
            yield doc["suite"], algorithm, setting, variant, seed, step, metric, value


def curves_csv(doc: Mapping[str, Any], suite: Any) -> str | None:
    """``curve_records`` as CSV (header ``CURVE_COLUMNS``); None for a run without curves."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CURVE_COLUMNS)
    rows = 0
    for row in curve_records(doc, suite):
        w.writerow(row)
        rows += 1
    return buf.getvalue() if rows else None


# ---- reading results.json -------------------------------------------------------------------

def results_path(where: str | Path) -> Path:
    p = Path(where)
    return p if p.name == "results.json" and not p.is_dir() else p / "results.json"


def load_results(where: str | Path) -> dict[str, Any]:
    """A results.json (or the folder holding one), checked enough to render; UserError otherwise."""
    path = results_path(where)
    if not path.is_file():
        raise UserError(f"{path.parent} has no results.json" if path.parent.is_dir()
                        else f"{where} is not a results folder (no such folder)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path} is not a readable results.json: {e}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object with suite, preset and records")
    for key, kind in (("suite", str), ("preset", str), ("records", list)):
        if not isinstance(doc.get(key), kind):
            raise UserError(f"{path}: {key!r} missing or not a {kind.__name__}")
    for i, r in enumerate(doc["records"]):
        ok = (isinstance(r, dict) and all(isinstance(r.get(k), str) for k in ("algorithm", "setting", "variant"))
              and isinstance(r.get("metrics"), dict)
              and all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in r["metrics"].values()))
        if not ok:
            raise UserError(f"{path}: record {i} needs algorithm, setting, variant (strings) and metrics (numbers)")
        r.setdefault("seed", i)
        r.setdefault("compile_seconds", 0.0)
        r.setdefault("run_seconds", 0.0)
    if not doc["records"]:
        raise UserError(f"{path}: no records")
    if doc.get("extras") is not None and not isinstance(doc["extras"], dict):
        raise UserError(f"{path}: 'extras' must be an object")
    doc["_path"] = str(path)
    return doc


def suite_of(doc: Mapping[str, Any], suite_file: str | Path | None = None) -> Any:
    from jaxplan.runner.suites import load_suite, load_suite_file

    if suite_file is not None:
        suite = load_suite_file(Path(suite_file))
    else:
        try:
            suite = load_suite(doc["suite"])
        except UserError:
            raise UserError(f"{doc['_path']}: suite {doc['suite']!r} is not in benchmarks/; "
                            "name its file with --suite") from None
    if suite.name != doc["suite"]:
        raise UserError(f"{doc['_path']} is a {doc['suite']} result, not {suite.name}")
    return suite


# Files that render or record results and do not change what a configuration computes.
RECORDING_FILES = ("jaxplan/cli.py", "jaxplan/runner/report.py", "jaxplan/runner/stats.py",
                   "jaxplan/runner/results.py", "jaxplan/runner/provenance.py")


def stale_files(doc: Mapping[str, Any], suite: Any) -> list[str] | None:
    """The files of the suite's code (its suite file and every repository module that
    importing its module loads, in a fresh interpreter; ``RECORDING_FILES`` apart) that
    differ between the commit the result ran and HEAD; None when that commit is unknown or
    not in this clone. Modules a suite imports only inside its functions (an environment
    made at run time) are not loaded by the import, so they are not counted."""
    import subprocess
    import sys

    from jaxplan.runner.provenance import REPO

    commit = (doc.get("provenance") or {}).get("git_commit")
    if not isinstance(commit, str) or not commit or commit == "unknown":
        return None
    listing = ("import importlib, sys; importlib.import_module(sys.argv[1]); "
               "print('\\n'.join(m.__file__ for m in list(sys.modules.values()) if getattr(m, '__file__', None)))")
    try:
        loaded = subprocess.run([sys.executable, "-c", listing, suite.module_name], cwd=REPO, capture_output=True,
                                text=True, timeout=300, check=True).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return None
    files = {Path(suite.path).resolve(), *(Path(f).resolve() for f in loaded)}
    rel = sorted({str(f.relative_to(REPO)) for f in files if f.is_relative_to(REPO) and ".venv" not in f.parts}
                 - set(RECORDING_FILES))
    try:
        out = subprocess.run(["git", "diff", "--name-only", commit, "HEAD", "--", *rel], cwd=REPO,
                             capture_output=True, text=True, timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return sorted(line for line in out.splitlines() if line)


def rendered_files(doc: Mapping[str, Any], suite: Any, out_dir: Path) -> dict[Path, str]:
    """The text files rendered from a results document: table.md, and curves.csv for a
    suite with curves."""
    curves = curves_csv(doc, suite)
    return {out_dir / "table.md": format_table(doc, suite), **({out_dir / CURVES_FILE: curves} if curves else {})}


def report(folder: str | Path, suite_file: str | Path | None = None) -> Path:
    """Rewrite FOLDER/table.md and the figures from FOLDER/results.json; returns table.md's path."""
    doc = load_results(folder)
    suite = suite_of(doc, suite_file)
    out_dir = Path(doc["_path"]).parent
    files = rendered_files(doc, suite, out_dir)  # everything computed before anything is written
    write_figures(doc, suite, out_dir)
    res.atomic_write_texts(files)
    return out_dir / "table.md"


# ---- two runs of one suite ------------------------------------------------------------------

def _describe(doc: Mapping[str, Any]) -> str:
    prov = doc.get("provenance") or {}
    seeds = prov.get("seeds") or sorted({r["seed"] for r in doc["records"]})
    span = f"{seeds[0]}-{seeds[-1]}" if seeds and list(seeds) == list(range(seeds[0], seeds[-1] + 1)) else str(seeds)
    commit = str(prov.get("git_commit") or "?")[:7] + (" (dirty)" if prov.get("git_dirty") else "")
    cpu = (prov.get("device") or {}).get("cpu") or (prov.get("device") or {}).get("device_kind") or "?"
    return f"`{Path(doc['_path']).parent}`: preset {doc['preset']}, seeds {span}, commit {commit}, {cpu}"


def check_same_suite(doc_a: Mapping[str, Any], doc_b: Mapping[str, Any]) -> None:
    if doc_a["suite"] != doc_b["suite"]:
        raise UserError(f"{doc_a['_path']} is {doc_a['suite']} but {doc_b['_path']} is {doc_b['suite']}: "
                        "compare two results of one suite")


def compare(doc_a: Mapping[str, Any], doc_b: Mapping[str, Any], suite: Any) -> str:
    """Markdown: each configuration of A and B side by side with intervals, B - A with its
    interval, and P(B > A); then P(B > A) over all configurations both ran."""
    check_same_suite(doc_a, doc_b)
    records = list(doc_a["records"]) + list(doc_b["records"])
    metric = table_metric(records, suite)
    if metric is None:
        raise UserError(f"{doc_a['_path']}: no metrics to compare")
    scale = float(suite.table.get("scale", 1.0))
    digits = int(suite.table.get("digits", 2 if scale == 1.0 else 1))
    higher = higher_is_better(suite, metric)
    ga, gb = groups(doc_a["records"]), groups(doc_b["records"])
    keys = list(ga) + [k for k in gb if k not in ga]
    pct = f"{stats.CONFIDENCE:.0%}"
    better = "higher" if higher else "lower"
    lines = [
        f"# {suite.name}: A against B",
        "",
        f"- A: {_describe(doc_a)}",
        f"- B: {_describe(doc_b)}",
        "",
        f"{metric}{' (x' + res.fmt(scale, 0) + ')' if scale != 1.0 else ''}: mean over seeds with its {pct} bootstrap "
        f"interval (* fewer than {stats.FEW_SEEDS} seeds: wide); B - A with the interval of the difference "
        f"(A's and B's seeds resampled independently); P(B > A): the probability that a seed of B scores "
        f"{better} than a seed of A (ties 1/2), with its interval. An interval of B - A that contains 0, or of "
        "P(B > A) that contains 0.5, does not tell A and B apart.",
        "",
        f"| setting | algorithm | variant | seeds A / B | A mean [{pct} CI] | B mean [{pct} CI] | B - A [{pct} CI] | P(B > A) [{pct} CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    xs, ys = [], []
    for k in keys:
        a = values(ga.get(k, []), metric)
        b = values(gb.get(k, []), metric)
        cells = []
        for v in (a, b):
            m, lo, hi = stats.interval([v])
            cells.append("-" if not v else f"{res.fmt(m * scale, digits)} {interval_text(lo, hi, len(v), scale, digits)}")
        if a and b:
            d, dlo, dhi = difference_interval(a, b)
            sa, sb = ([x for x in a], [x for x in b]) if higher else ([-x for x in a], [-x for x in b])
            p, plo, phi = stats.probability_of_improvement_interval([sb], [sa])
            n = min(len(a), len(b))
            cells += [f"{res.fmt(d * scale, digits)} {interval_text(dlo, dhi, n, scale, digits)}",
                      f"{res.fmt(p, 2)} {interval_text(plo, phi, n, 1.0, 2)}"]
            xs.append(sb)
            ys.append(sa)
        else:
            cells += ["only in " + ("A" if a else "B"), "-"]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {len(a)} / {len(b)} | " + " | ".join(cells) + " |")
    if xs:
        p, lo, hi = stats.probability_of_improvement_interval(xs, ys)
        n = min(len(t) for t in xs + ys)
        lines += ["", f"Over the {len(xs)} configurations both ran (each a task): P(B > A) = {res.fmt(p, 2)} "
                  f"{interval_text(lo, hi, n, 1.0, 2)}."]
    return "\n".join(lines) + "\n"


def difference_interval(a: Sequence[float], b: Sequence[float], reps: int = stats.REPS,
                        seed: int = stats.SEED) -> tuple[float, float, float]:
    """mean(b) - mean(a) and its percentile interval, a's and b's runs resampled independently."""
    ra = stats.stratified_replicates([a], reps, seed).mean(axis=1)
    rb = stats.stratified_replicates([b], reps, seed + 1).mean(axis=1)
    lo, hi = stats.percentile_interval(rb - ra)
    return float(np.mean(b) - np.mean(a)), lo, hi
