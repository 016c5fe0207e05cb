"""CI smoke benchmarks: every declared suite runs its smoke preset through the CLI.

A suite joins this test by being declared in benchmarks/ (no edit here): the results file
must match the schema and the suite's own [[smoke.checks]] thresholds must hold.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import cli_env
from jaxplan.runner.suites import all_suites, suite_paths
from schema import check_results, matching

SUITES = sorted(suite_paths())


def test_every_suite_file_parses_and_has_a_smoke_preset():
    suites = all_suites()
    assert {s.name for s in suites} == set(SUITES)
    for s in suites:
        assert "smoke" in s.presets, f"{s.name} has no smoke preset"


@pytest.fixture(scope="session")
def shared_datasets(tmp_path_factory) -> Path:
    """One dataset folder for every smoke run of the test session (all workers): suites whose
    smoke presets draw the same mazes generate them once (datasets are written atomically
    and keyed by everything that defines them). Checkpoints stay per run."""
    folder = tmp_path_factory.getbasetemp().parent / "smoke-datasets"
    folder.mkdir(exist_ok=True)
    return folder


@pytest.mark.parametrize("name", SUITES)
def test_smoke_preset_runs_and_meets_thresholds(name, tmp_path, shared_datasets):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "datasets").symlink_to(shared_datasets, target_is_directory=True)
    r = subprocess.run(
        [sys.executable, "-m", "jaxplan", "bench", name, "--preset", "smoke", "--out", str(tmp_path),
         "--cache", str(cache)],
        capture_output=True, text=True, env=cli_env(), timeout=1200,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    doc = json.loads((tmp_path / name / "smoke" / "results.json").read_text())
    check_results(doc, name, "smoke")
    assert (tmp_path / name / "smoke" / "table.md").read_text().strip()
    suite = next(s for s in all_suites() if s.name == name)
    preset = suite.presets["smoke"]
    assert len(doc["records"]) == len(preset.configurations) * len(preset.seeds)
    for check in suite.smoke_checks:
        values = matching(doc, check)
        assert values, f"no records match smoke check {check}"
        mean = sum(values) / len(values)
        if "min" in check:
            assert mean >= check["min"], f"{check['metric']} {mean} < {check['min']} ({check})"
        if "max" in check:
            assert mean <= check["max"], f"{check['metric']} {mean} > {check['max']} ({check})"
