"""``jaxplan report``: table.md and figures rendered again from results.json alone, the
comparison of two runs, and bad input (one line, exit status 2, nothing written)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, cli_env, cli_here, fixture_suite_text
from jaxplan.cli import _seed_list
from jaxplan.errors import UserError
from jaxplan.runner import report
from jaxplan.runner.bench import run_suite
from jaxplan.runner.suites import load_suite_file

pytestmark = pytest.mark.xdist_group("runner")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxplan", *args], capture_output=True, text=True,
                          env=cli_env(), timeout=300)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The fixture suite's smoke preset on seeds 0-1 (A) and 2-4 (B)."""
    tmp = tmp_path_factory.mktemp("runs")
    (tmp / "fixture.toml").write_text(fixture_suite_text())
    suite = load_suite_file(tmp / "fixture.toml")
    a = run_suite(suite, "smoke", tmp / "a", log=lambda m: None)
    b = run_suite(suite, "smoke", tmp / "b", seeds=(2, 3, 4), log=lambda m: None)
    return suite, a, b


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_report_rewrites_the_table_bench_wrote(two_runs):
    suite, a, _ = two_runs
    written = (a / "table.md").read_text()
    assert "| loss mean | IQM | 95% CI of the mean |" in written and "]* |" in written  # 2 seeds: marked wide
    (a / "table.md").unlink()
    (a / report.PROFILE_FILE).unlink()
    assert report.report(a, suite.path) == a / "table.md"
    assert (a / "table.md").read_text() == written
    assert (a / report.PROFILE_FILE).stat().st_size > 0


def test_committed_tables_are_what_report_renders():
    """Every committed table.md is the rendering of its results.json (`jaxplan report`)."""
    found = sorted((REPO / "results").rglob("results.json"))
    assert found
    for path in found:
        doc = report.load_results(path)
        table = report.format_table(doc, report.suite_of(doc))
        assert table == (path.parent / "table.md").read_text(), f"{path.parent}: run `jaxplan report {path.parent}`"


def test_compare_two_runs(two_runs):
    suite, a, b = two_runs
    da, db = report.load_results(a), report.load_results(b)
    text = report.compare(da, db, suite)
    rows = [line for line in text.splitlines() if line.startswith("| easy |") or line.startswith("| hard |")]
    assert len(rows) == 4 and all("| 2 / 3 |" in row for row in rows), text
    assert "seeds 0-1" in text and "seeds 2-4" in text and "Over the 4 configurations" in text
    same = report.compare(da, da, suite)  # a run against itself: no difference, a draw
    assert all("| 0.50 [" in line for line in same.splitlines() if line.startswith("| easy |"))
    r = _cli("report", str(a), str(b), "--suite", str(suite.path))
    assert r.returncode == 0 and r.stdout == text, r.stderr


def _bad(tmp_path: Path, case: str) -> list[str]:
    good = tmp_path / "good"
    good.mkdir()
    (good / "results.json").write_text(json.dumps({"suite": "soap-corridor", "preset": "smoke", "records": [
        {"algorithm": "ppo", "setting": "corridor-3", "variant": "default", "seed": 0, "metrics": {"return": 0.1}}]}))
    if case == "no results.json":
        (tmp_path / "empty").mkdir()
        return [str(tmp_path / "empty")]
    if case == "not a folder":
        return [str(tmp_path / "nowhere")]
    if case == "malformed":
        (tmp_path / "bad").mkdir()
        (tmp_path / "bad" / "results.json").write_text('{"suite": "soap-corridor", "records": [')
        return [str(tmp_path / "bad")]
    if case == "bad record":
        (tmp_path / "bad").mkdir()
        (tmp_path / "bad" / "results.json").write_text(json.dumps(
            {"suite": "soap-corridor", "preset": "smoke", "records": [{"algorithm": "ppo", "metrics": {}}]}))
        return [str(tmp_path / "bad")]
    if case == "unknown suite":
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "results.json").write_text(
            (good / "results.json").read_text().replace("soap-corridor", "no-such-suite"))
        return [str(tmp_path / "other")]
    if case == "two suites":
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "results.json").write_text(
            (good / "results.json").read_text().replace("soap-corridor", "soap-classic"))
        return [str(good), str(tmp_path / "other")]
    if case == "three":
        return [str(good)] * 3
    raise AssertionError(case)


BAD = {"no results.json": "has no results.json", "not a folder": "is not a results folder",
       "malformed": "is not a readable results.json", "bad record": "record 0 needs algorithm",
       "unknown suite": "suite 'no-such-suite' is not in benchmarks/", "two suites": "compare two results of one suite",
       "three": "report takes one results folder, or two"}


@pytest.mark.parametrize("case", sorted(BAD))
def test_report_bad_input_exit_2_nothing_written(case, tmp_path, capsys):
    args = _bad(tmp_path, case)
    before = _files(tmp_path)
    status, stdout, stderr = cli_here(capsys, "report", *args)
    assert status == 2, (status, stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxplan: error:") and BAD[case] in lines[0], stderr
    assert stdout == "" and _files(tmp_path) == before


def test_old_results_without_newer_fields_render(tmp_path):
    """A results.json from before provenance.preset_options and extras (format 1) renders."""
    (tmp_path / "results.json").write_text(json.dumps({"suite": "soap-classic", "preset": "cpu", "records": [
        {"algorithm": a, "setting": "cartpole", "variant": "default", "seed": s, "metrics": {"return": v + s}}
        for a, v in (("ppo", 400.0), ("soap", 480.0)) for s in range(3)]}))
    report.report(tmp_path)
    table = (tmp_path / "table.md").read_text()
    assert "| cartpole | soap | default | 3 | 481.0 |" in table and "| SOAP > PPO | 1 | 3 / 3 | 1.00 |" in table
    assert "## Normalised scores" not in table  # no random_return: no normalised scores


def test_seed_ranges():
    assert _seed_list("3") == (0, 1, 2) and _seed_list("5-9") == (5, 6, 7, 8, 9) and _seed_list("4-4") == (4,)
    for bad in ("0", "9-5", "a-b", "-3", "2-"):
        with pytest.raises(UserError):
            _seed_list(bad)


@pytest.mark.parametrize("folder", ["soap-corridor", "calvin-2d"])
def test_curves_csv_is_every_curve_point_in_long_format(folder):
    """curves.csv holds one row per (configuration, seed, step, metric) of the curves in
    results.json: agents per seed, planners per seed where the run kept per-seed curves and
    older results as their mean over seeds."""
    import csv
    import io
    import math

    doc = report.load_results(REPO / "results" / folder)
    suite = report.suite_of(doc)
    rows = list(csv.DictReader(io.StringIO(report.curves_csv(doc, suite))))
    assert tuple(rows[0]) == report.CURVE_COLUMNS and {r["suite"] for r in rows} == {folder}
    expected = 0
    for label, extra in doc["extras"].items():
        if "curve_return" in extra:  # agents: (seeds, steps)
            expected += sum(v is not None for row in extra["curve_return"] for v in row)
            a, s, v = label.split("/")
            first = next(r for r in rows if (r["algorithm"], r["setting"], r["variant"]) == (a, s, v))
            assert float(first["value"]) == pytest.approx(next(x for x in extra["curve_return"][0] if x is not None))
        elif "curve_per_seed" in extra:  # planners: (seeds, epochs)
            expected += sum(x is not None and math.isfinite(x) for m in ("val_loss", "success")
                            for row in extra["curve_per_seed"].get(m) or () for x in row)
            a, s, v = label.split("/")
            seeds = {r["seed"] for r in rows if (r["algorithm"], r["setting"], r["variant"]) == (a, s, v)}
            assert "mean" not in seeds and len(seeds) == len(extra["curve_per_seed"]["val_loss"])
        else:  # planners' older results: means over seeds per epoch
            expected += sum(x is not None and math.isfinite(x) for m in ("val_loss", "success")
                            for x in extra["curve"].get(m) or ())
    assert len(rows) == expected > 0


@pytest.mark.slow
def test_stale_files_are_the_suites_code_changed_since_the_runs_commit():
    import subprocess

    doc = report.load_results(REPO / "results" / "soap-mujoco")
    suite = report.suite_of(doc)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    changed = subprocess.run(["git", "diff", "--name-only", doc["provenance"]["git_commit"], "HEAD"], cwd=REPO,
                             capture_output=True, text=True, check=True).stdout.split()
    stale = report.stale_files(doc, suite)
    assert stale and set(stale) <= set(changed)
    assert "jaxplan/agents/suite.py" in stale and not set(stale) & set(report.RECORDING_FILES)
    assert report.stale_files({**doc, "provenance": {"git_commit": head}}, suite) == []
    assert report.stale_files({**doc, "provenance": {"git_commit": "0" * 40}}, suite) is None
    assert report.stale_files({**doc, "provenance": {}}, suite) is None


def test_a_table_describes_its_preset_as_run_once_the_suite_file_has_changed():
    from jaxplan.runner.report import preset_lines
    from jaxplan.runner.suites import load_suite

    suite = load_suite("soap-mujoco")
    rec = lambda alg, setting, seed: {"algorithm": alg, "setting": setting, "variant": "default", "seed": seed}
    same = [rec("ppo-lstm", "reacher", s) for s in range(3)]  # what lstm-check runs
    assert preset_lines(same, suite, "lstm-check")[0] == f"Preset `lstm-check`: {suite.presets['lstm-check'].description}."
    fewer = [rec(a, "reacher", 0) for a in ("ppo", "soap")]  # cpu runs more tasks and agents than this
    line = preset_lines(fewer, suite, "cpu")[0]
    assert "as this run ran it: ppo, soap on reacher (default), seeds 0" in line
    assert suite.presets["cpu"].description not in line
    # the same configurations run with other options than the suite file's now
    check = suite.presets["lstm-check"]
    assert preset_lines(same, suite, "lstm-check", dict(check.options))[0].endswith(f"{check.description}.")
    other = {**check.options, "total_steps": 1, "not_in_the_preset": [1, 2]}
    line = preset_lines(same, suite, "lstm-check", other)[0]
    assert "as this run ran it: ppo-lstm on reacher" in line
    # each option that differs, with the preset's value; the options that agree are not listed
    assert f"total_steps = 1 (the preset: {check.options['total_steps']})" in line
    assert "not_in_the_preset = [1, 2] (the preset: unset)" in line
    assert all(f"{k} =" not in line for k in check.options if k != "total_steps")
    first = next(iter(check.options))  # an option the preset has and the run did not record
    without = {k: v for k, v in check.options.items() if k != first}
    assert f"{first} = unset (the preset: " in preset_lines(same, suite, "lstm-check", without)[0]


def test_a_preset_without_a_description_is_described_by_its_run_alone(suite_file):
    from jaxplan.runner.report import preset_lines
    from jaxplan.runner.suites import load_suite

    suite = load_suite(str(suite_file))
    smoke = suite.presets["smoke"]
    assert not smoke.description
    records = [{"algorithm": a, "setting": s, "variant": v, "seed": i} for a, s, v in smoke.configurations
               for i in smoke.seeds]
    line = preset_lines(records, suite, "smoke", dict(smoke.options))[0]
    assert line.startswith("Preset `smoke` as this run ran it:") and "other configurations" not in line
    assert "other configurations" in preset_lines(records[:1], suite, "smoke", dict(smoke.options))[0]


def test_a_diverged_seed_is_counted_in_its_row_not_averaged_silently(tmp_path):
    """A seed whose metric ended NaN (null in results.json, named in the record's not_finite) is
    counted in its row's seeds cell, with a note under the table; the row's statistics are the
    finite seeds'. A null that is not marked so (a metric that does not apply) is not counted."""
    returns = {"ppo": [400.0, 410.0, None], "soap": [480.0, None, 500.0]}
    (tmp_path / "results.json").write_text(json.dumps({"suite": "soap-classic", "preset": "cpu", "records": [
        {"algorithm": a, "setting": "cartpole", "variant": "default", "seed": s, "metrics": {"return": v},
         **({"not_finite": ["return"]} if v is None and a == "soap" else {})}
        for a, vs in returns.items() for s, v in enumerate(vs)]}))
    report.report(tmp_path)
    table = (tmp_path / "table.md").read_text()
    assert "| cartpole | soap | default | 3 (1 not finite) | 490.0 |" in table
    assert "| cartpole | ppo | default | 3 | 405.0 |" in table
    assert "counts k seeds whose return ended NaN or infinite" in table


def test_a_table_without_diverged_seeds_has_no_note_on_them(tmp_path):
    (tmp_path / "results.json").write_text(json.dumps({"suite": "soap-classic", "preset": "cpu", "records": [
        {"algorithm": "ppo", "setting": "cartpole", "variant": "default", "seed": s, "metrics": {"return": 1.0 + s}}
        for s in range(2)]}))
    report.report(tmp_path)
    assert "not finite" not in (tmp_path / "table.md").read_text()
