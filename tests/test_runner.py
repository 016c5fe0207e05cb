"""The benchmark runner: results files, resume, determinism, sharding, bad input."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import cli_env, cli_here, fixture_suite_text
from jaxplan.runner import results as res
from jaxplan.runner.bench import run_suite
from jaxplan.runner.watchdog import IdleWatchdog
from jaxplan.runner.seeds import map_seed_batches, run_seeds, seed_batches
from jaxplan.runner.suites import load_suite_file
from schema import check_results

pytestmark = pytest.mark.xdist_group("runner")


def _run(suite_file: Path, out: Path, **kw) -> dict:
    suite = load_suite_file(suite_file)
    d = run_suite(suite, "smoke", out, log=lambda m: None, **kw)
    return json.loads((d / "results.json").read_text())


def _cli(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxplan", *args], capture_output=True, text=True,
                          env=cli_env(**env), timeout=300)


def test_results_files_have_schema_and_provenance(suite_file, tmp_path):
    doc = _run(suite_file, tmp_path / "out")
    check_results(doc, "fixture", "smoke")
    assert len(doc["records"]) == 4 * 2
    assert {r["seed"] for r in doc["records"]} == {0, 1}
    d = tmp_path / "out" / "fixture" / "smoke"
    rows = list(csv.DictReader((d / "runs.csv").open()))
    assert len(rows) == 8 and float(rows[0]["loss"]) == pytest.approx(doc["records"][0]["metrics"]["loss"])
    table = (d / "table.md").read_text()
    assert "| easy | sgd | a | 2 |" in table and "| 0.50 |" in table  # published beside measured
    assert doc["extras"]["sgd/easy/a"] == {"steps": 10}
    assert not list(d.glob(".partial*")) and not list(d.glob("*.tmp"))


def test_a_diverged_seed_is_warned_of_stored_as_null_and_marked_in_the_table(suite_file, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXPLAN_TEST_NAN_AT", "sgd/easy/a")
    lines: list[str] = []
    d = run_suite(load_suite_file(suite_file), "smoke", tmp_path / "out", log=lines.append)
    assert any("warning: loss is not finite (NaN or infinite) for seed 0" in x for x in lines), lines
    doc = json.loads((d / "results.json").read_text())
    losses = [r["metrics"]["loss"] for r in doc["records"] if r["algorithm"] == "sgd" and r["setting"] == "easy"]
    assert losses[0] is None and isinstance(losses[1], float)
    marked = {(r["algorithm"], r["setting"], r["seed"]): r["not_finite"] for r in doc["records"] if "not_finite" in r}
    assert marked == {("sgd", "easy", 0): ["loss"]}
    table = (d / "table.md").read_text()
    assert "| easy | sgd | a | 2 (1 not finite) |" in table and "| hard | sgd | a | 2 |" in table


def test_preset_subfolder_keeps_presets_apart(tmp_path):
    """A preset with ``subfolder`` writes OUT/SUITE/SUBFOLDER and leaves the other presets' files."""
    smoke_preset = fixture_suite_text().split("[presets.smoke]")[1]
    extra_preset = '[presets.extra]\nsubfolder = "extra"' + smoke_preset.replace("[presets.smoke.options]", "[presets.extra.options]")
    text = fixture_suite_text() + extra_preset
    p = tmp_path / "fixture.toml"
    p.write_text(text)
    suite = load_suite_file(p)
    assert suite.presets["extra"].subfolder == "extra" and suite.presets["smoke"].subfolder == "smoke"
    run_suite(suite, "smoke", tmp_path / "out", log=lambda m: None)
    d = run_suite(suite, "extra", tmp_path / "out", log=lambda m: None)
    assert d == tmp_path / "out" / "fixture" / "extra"
    check_results(json.loads((d / "results.json").read_text()), "fixture", "extra")
    assert (tmp_path / "out" / "fixture" / "smoke" / "results.json").exists()


def test_same_seed_same_numbers_and_seeds_differ(suite_file, tmp_path):
    a = _run(suite_file, tmp_path / "a")
    b = _run(suite_file, tmp_path / "b")
    assert [r["metrics"] for r in a["records"]] == [r["metrics"] for r in b["records"]]
    by_seed = {r["seed"]: r["metrics"]["loss"] for r in a["records"] if r["algorithm"] == "sgd" and r["setting"] == "easy"}
    assert by_seed[0] != by_seed[1]


def test_interrupted_sweep_resumes_without_redoing(suite_file, tmp_path):
    out = tmp_path / "out"
    marker = tmp_path / "ran.txt"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_CRASH_AT="momentum/easy/a",
             JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 130, r.stderr
    d = out / "fixture" / "smoke"
    assert not (d / "results.json").exists()  # nothing half written
    assert marker.read_text().split() == ["sgd/easy/a", "sgd/hard/a"]
    marker.unlink()
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 0, r.stderr
    assert marker.read_text().split() == ["momentum/easy/a", "momentum/hard/a"]
    assert "resuming: 2 already done" in r.stderr
    resumed = json.loads((d / "results.json").read_text())
    fresh = _run(suite_file, tmp_path / "fresh")
    assert [r["metrics"] for r in resumed["records"]] == [r["metrics"] for r in fresh["records"]]
    # the provenance names both invocations and what each ran
    first, second = resumed["provenance"]["segments"]
    assert first["configurations"] == ["sgd/easy/a", "sgd/hard/a"]
    assert second["configurations"] == ["momentum/easy/a", "momentum/hard/a"]
    assert second["started"] == resumed["provenance"]["started"] and first["started"] <= second["started"]
    assert all(s["git_commit"] == resumed["provenance"]["git_commit"] and "cpu" in s for s in (first, second))
    device = resumed["provenance"]["device"]
    assert all(s[k] == device[k] for s in (first, second) for k in ("native_cpu_kernels", "native_mujoco_step"))
    assert isinstance(device["native_mujoco_step"], bool)
    assert [s["configurations"] for s in fresh["provenance"]["segments"]] == [first["configurations"]
                                                                              + second["configurations"]]


@pytest.mark.slow
def test_a_stalled_configuration_stops_the_sweep_with_one_line_and_resumes(suite_file, tmp_path):
    """A configuration that stops using the CPU (a deadlocked XLA:CPU pool) ends the run
    after JAXPLAN_IDLE_LIMIT seconds with exit status 3 and one line naming it, instead of
    sleeping forever; the configurations finished before it are kept."""
    out = tmp_path / "out"
    marker = tmp_path / "ran.txt"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_STALL_AT="momentum/easy/a",
             JAXPLAN_IDLE_LIMIT="2", JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 3, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("jaxplan: error:")]
    assert len(errors) == 1 and "no progress in fixture/smoke momentum/easy/a" in errors[0], r.stderr
    assert "Traceback" not in r.stderr
    d = out / "fixture" / "smoke"
    assert not (d / "results.json").exists()
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 0, r.stderr
    assert "resuming: 2 already done" in r.stderr


def test_idle_watchdog_waits_through_busy_stretches_and_fires_once_idle():
    fired = []
    with IdleWatchdog(0.6, lambda doing, cpu, idle: fired.append((doing, cpu, idle)), poll_s=0.1) as watchdog:
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:  # busy: more than the limit, never idle for it
            sum(i * i for i in range(1000))
        assert fired == []
        watchdog.doing = "the idle part"
        time.sleep(1.5)
    assert len(fired) == 1
    doing, cpu, idle = fired[0]
    assert doing == "the idle part" and idle >= 0.6 and cpu < 0.1
    with IdleWatchdog(0, lambda doing, cpu, idle: fired.append(1)):  # 0 = off
        time.sleep(0.3)
    assert len(fired) == 1


def test_idle_watchdog_does_not_take_a_stopped_process_for_a_deadlocked_one():
    """Ctrl-Z / SIGSTOP stops the watchdog's thread with the rest: after SIGCONT the
    stopped seconds are not idleness (before, the resumed run exited as deadlocked)."""
    import signal
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", (
        "import os, sys, time\n"
        "from jaxplan.runner.watchdog import IdleWatchdog\n"
        "with IdleWatchdog(1.0, lambda *a: os._exit(3), poll_s=0.1):\n"
        "    print('ready', flush=True)\n"
        "    t_end = time.monotonic() + 4.0\n"
        "    while time.monotonic() < t_end:\n"
        "        sum(i * i for i in range(1000))\n"
    )], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        child.send_signal(signal.SIGSTOP)
        time.sleep(2.5)  # longer than the idle limit
        child.send_signal(signal.SIGCONT)
        assert child.wait(timeout=60) == 0
    finally:
        child.kill()


@pytest.mark.parametrize("value", ["soon", "-1", "nan"])
def test_a_bad_idle_limit_is_one_line_and_writes_nothing(suite_file, tmp_path, value, monkeypatch, capsys):
    monkeypatch.setenv("JAXPLAN_IDLE_LIMIT", value)
    status, _, stderr = cli_here(capsys, "bench", str(suite_file), "--out", str(tmp_path / "out"))
    assert status == 2
    assert stderr.strip().count("\n") == 0 and "JAXPLAN_IDLE_LIMIT must be a number of seconds" in stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_changed_suite_does_not_resume_stale_partial(suite_file, tmp_path):
    out = tmp_path / "out"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_CRASH_AT="sgd/hard/a")
    assert r.returncode == 130
    suite_file.write_text(fixture_suite_text(steps=12))
    marker = tmp_path / "ran.txt"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 0, r.stderr
    assert len(marker.read_text().split()) == 4


@pytest.mark.slow  # a CLI run on four host devices: make test-all
def test_sharded_over_four_devices_gives_same_numbers(tmp_path):
    p = tmp_path / "fixture.toml"
    p.write_text(fixture_suite_text(seeds=3))  # 3 seeds on 4 devices: exercises the padding
    one = _run(p, tmp_path / "one")
    r = _cli("bench", str(p), "--out", str(tmp_path / "four"),
             XLA_FLAGS="--xla_force_host_platform_device_count=4")
    assert r.returncode == 0, r.stderr
    four = json.loads((tmp_path / "four" / "fixture" / "smoke" / "results.json").read_text())
    assert four["provenance"]["device"]["device_count"] == 4
    assert one["provenance"]["device"]["device_count"] == 1
    for a, b in zip(one["records"], four["records"]):
        assert a["seed"] == b["seed"]
        for k in a["metrics"]:
            assert b["metrics"][k] == pytest.approx(a["metrics"][k], rel=1e-5, abs=1e-6)


def test_seed_batches_pad_the_last_batch_and_keep_the_order():
    assert [b.tolist() for b in seed_batches(5, 2)] == [[0, 1], [2, 3], [4, 4]]
    assert [b.tolist() for b in seed_batches(2, 3)] == [[0, 1, 1]]
    widths = []

    def fn(x, shift):
        widths.append(x["a"].shape[0])
        return {"a": x["a"] * 10 + shift}

    out = map_seed_batches(fn, {"a": jnp.arange(5)}, 1, width=2)
    assert out["a"].tolist() == [1, 11, 21, 31, 41] and widths == [2, 2, 2]
    run = run_seeds(lambda k: {"k": jax.random.key_data(k)}, [3, 9, 4], seed_batch=2)
    assert run.outputs["k"].tolist() == [np.asarray(jax.random.key_data(jax.random.key(s))).tolist() for s in (3, 9, 4)]


def test_more_seeds_leave_each_seeds_numbers_unchanged(tmp_path):
    """``--seeds 3`` on a preset of 2 seeds: seeds 0 and 1 exactly as in the 2-seed run,
    which ran them as one program of width 2 (as does the 3-seed run, in two batches)."""
    p = tmp_path / "fixture.toml"
    p.write_text(fixture_suite_text())
    two = _run(p, tmp_path / "two")
    assert two["provenance"]["seed_batch"] == 2
    suite = load_suite_file(p)
    messages = []
    d = run_suite(suite, "smoke", tmp_path / "three", seeds=(0, 1, 2), log=messages.append)
    three = json.loads((d / "results.json").read_text())
    assert "x 3 seeds (2 per program)" in messages[0]
    pick = lambda doc: {(r["algorithm"], r["setting"], r["seed"]): r["metrics"] for r in doc["records"]}
    a, b = pick(two), pick(three)
    assert len(b) == len(a) * 3 // 2 and all(b[k] == v for k, v in a.items())


def test_atomic_write_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "f.json"
    target.write_text("old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        res.atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def test_result_files_are_replaced_together(tmp_path, monkeypatch):
    """A failure while the three files are written leaves every old one as it was (and no
    temporary file); without one, all three are replaced."""
    files = {tmp_path / n: "new" for n in ("results.json", "runs.csv", "table.md")}
    for p in files:
        p.write_text("old")
    real_fdopen, opened = os.fdopen, []

    def fail_on_the_third(fd, *args, **kwargs):
        opened.append(fd)
        if len(opened) == 3:
            os.close(fd)
            raise OSError("disk full")
        return real_fdopen(fd, *args, **kwargs)

    monkeypatch.setattr(os, "fdopen", fail_on_the_third)
    with pytest.raises(OSError, match="disk full"):
        res.atomic_write_texts(files)
    assert all(p.read_text() == "old" for p in files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json", "runs.csv", "table.md"]
    monkeypatch.setattr(os, "fdopen", real_fdopen)
    res.atomic_write_texts(files)
    assert all(p.read_text() == "new" for p in files)


def test_bad_suite_file_types_are_one_line_errors(tmp_path):
    """A file that is not UTF-8 and wrongly typed sections raise the runner's one-line errors
    (which the CLI prints with exit status 2: test_bad_suite_files_exit_2_with_one_line)."""
    from jaxplan.errors import ConfigError, UserError
    from jaxplan.runner.suites import load_suite_file

    p = tmp_path / "fixture.toml"
    p.write_bytes(fixture_suite_text().encode() + b"# caf\xe9\n")
    with pytest.raises(UserError, match="is not UTF-8 text"):
        load_suite_file(p)
    text = fixture_suite_text()
    cases = [
        ("table = 5\n" + text.replace('[table]\nmetric = "loss"\n', ""), "[table] must be a table"),
        ("published = 5\n" + text.replace("[published.sgd.easy]\na = 0.5\n", ""), "[published.ALGORITHM] tables"),
        (text.replace("a = 0.5", 'a = "high"'), "[published.ALGORITHM] tables"),
    ]
    for bad, message in cases:
        p.write_text(bad)
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_suite_file(p)


@pytest.mark.slow
def test_a_partial_file_of_another_shape_is_a_one_line_error(suite_file, tmp_path):
    out = tmp_path / "out"
    d = out / "fixture" / "smoke"
    d.mkdir(parents=True)
    (d / ".partial-smoke.json").write_text('{"fingerprint": "x", "configurations": [1, 2]}')
    r = _cli("bench", str(suite_file), "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "is not one this runner wrote" in r.stderr.strip().splitlines()[-1]
    r = _cli("bench", str(suite_file), "--out", str(out), "--fresh")  # --fresh starts over
    assert r.returncode == 0, r.stderr


def test_a_partial_file_of_other_seeds_is_kept_and_named(suite_file, tmp_path):
    """A sweep with other seeds would overwrite the unfinished one's partial file at its
    first finished configuration: it stops before anything trains, naming those seeds."""
    from jaxplan.errors import UserError

    d = tmp_path / "out" / "fixture" / "smoke"
    d.mkdir(parents=True)
    entry = {"metrics": [{"loss": 1.0}], "compile_seconds": 1.0, "run_seconds": 2.0, "key": "k"}
    other = json.dumps({"fingerprint": res.fingerprint("smoke", [5]), "seeds": [5],
                        "configurations": {"sgd/easy/a": entry}})
    (d / ".partial-smoke.json").write_text(other)
    with pytest.raises(UserError, match=r"holds 1 finished configurations of another sweep .*other seeds \(seeds 5\).*--fresh"):
        _run(suite_file, tmp_path / "out")
    assert (d / ".partial-smoke.json").read_text() == other and not (d / "results.json").exists()
    _run(suite_file, tmp_path / "out", fresh=True)  # --fresh discards it
    assert not (d / ".partial-smoke.json").exists() and (d / "results.json").exists()


def test_an_unwritable_output_is_found_before_anything_trains(suite_file, tmp_path):
    out = tmp_path / "out"
    (out / "fixture" / "smoke" / "table.md").mkdir(parents=True)  # not a file: cannot be replaced
    marker = tmp_path / "ran.txt"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "it exists and is not a file" in r.stderr.strip().splitlines()[-1]
    assert not marker.exists()  # nothing trained


def test_sigterm_stops_a_sweep_as_ctrl_c_does(suite_file, tmp_path):
    out = tmp_path / "out"
    marker = tmp_path / "ran.txt"
    r = _cli("bench", str(suite_file), "--out", str(out), JAXPLAN_TEST_SIGTERM_AT="momentum/easy/a",
             JAXPLAN_TEST_MARKER=str(marker))
    assert r.returncode == 130 and "interrupted; finished configurations are kept" in r.stderr, r.stderr
    d = out / "fixture" / "smoke"
    assert not (d / "results.json").exists()
    assert len(json.loads((d / ".partial-smoke.json").read_text())["configurations"]) == 2


BAD_SUITES = {
    "not toml": ("name = [", "is not valid TOML"),
    "unknown key": ("bogus = 1\n" + fixture_suite_text(), "unknown key 'bogus'"),
    "unknown algorithm": (fixture_suite_text().replace('["sgd", "momentum"]', '["sgd", "adam"]'),
                          "unknown 'adam'; allowed: sgd, momentum"),
    "bad seeds": (fixture_suite_text().replace("seeds = 2", "seeds = -1"), "seeds must be >= 1"),
    "missing module": (fixture_suite_text(module="no_such_module_xyz"), "cannot import module"),
    "bad option value": (fixture_suite_text().replace("steps = 10", "steps = -3"), "option steps must be a positive integer"),
    "bad seed_batch": (fixture_suite_text().replace("seeds = 2", "seeds = 2\nseed_batch = 0"),
                       "seed_batch must be a positive integer"),
    "bad subfolder": (fixture_suite_text().replace("seeds = 2", 'seeds = 2\nsubfolder = "../up"'),
                      "subfolder must be a plain folder name"),
    "bad better": (fixture_suite_text().replace('metric = "loss"\n[published', 'metric = "loss"\nbetter = "up"\n[published'),
                   '[table] better must be "higher" or "lower"'),
    "bad normalised": (fixture_suite_text() + '[published_normalised.sgd]\neasy = "high"\n',
                       "[published_normalised.ALGORITHM] tables must map settings to numbers"),
}


@pytest.mark.parametrize("case", sorted(BAD_SUITES))
def test_bad_suite_files_exit_2_with_one_line(case, tmp_path, capsys):
    text, expected = BAD_SUITES[case]
    p = tmp_path / "fixture.toml"
    p.write_text(text)
    status, _, stderr = cli_here(capsys, "bench", str(p), "--out", str(tmp_path / "out"))
    assert status == 2, (status, stderr)
    err = stderr.strip().splitlines()
    assert err[-1].startswith("jaxplan: error:") and expected in err[-1], stderr
    assert not (tmp_path / "out" / "fixture" / "smoke" / "results.json").exists()


def test_a_bad_suite_file_ends_the_jaxplan_process_with_status_2_and_no_traceback(tmp_path):
    """The cases above through a process of their own: the status reaches the shell and no
    traceback is printed."""
    text, expected = BAD_SUITES["not toml"]
    p = tmp_path / "fixture.toml"
    p.write_text(text)
    r = _cli("bench", str(p), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, (r.returncode, r.stderr)
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("jaxplan: error:") and expected in last, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args,expected", [
    (["bench", "no-such-suite"], "unknown suite 'no-such-suite'; allowed: "),
    (["bench", "env-speed", "--preset", "huge"], "unknown preset 'huge' for suite env-speed; allowed: smoke, cpu, full"),
    (["bench", "env-speed", "--seeds", "two"], "--seeds must be a positive integer"),
    (["bench", "env-speed", "--seeds", "9-5"], "--seeds must be a positive integer N or a range A-B with A <= B"),
    (["bench", "/nonexistent/suite.toml"], "cannot read suite file"),
    (["frobnicate"], "invalid choice"),
    ([], "required"),
])
def test_cli_bad_input_exit_2(args, expected, capsys):
    status, _, stderr = cli_here(capsys, *args)
    assert status == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxplan: error:") and expected in lines[0], stderr


def test_cli_list_shows_suites_and_presets():
    r = _cli("list")
    assert r.returncode == 0, r.stderr
    assert "env-speed [default]" in r.stdout and "smoke:" in r.stdout


PLANNER_SUITE = """
name = "resume-keys"
module = "jaxplan.planners.suite"
[table]
metric = "success"
[presets.smoke]
seeds = 2
algorithms = ["vin", "calvin"]
settings = ["fully-observable"]
variants = ["standard"]
[presets.smoke.options]
epochs = 2
[presets.smoke.options.calvin]
iterations = ITERATIONS
"""


def test_resume_keys_follow_each_configurations_own_options(tmp_path):
    """Editing one planner's sub-table changes that planner's resume key only; a change of
    the shared options or of the seeds changes every key."""
    from jaxplan.planners import suite as module
    from jaxplan.runner.bench import configuration_key

    def keys(iterations=40, epochs=2, seeds=None):
        p = tmp_path / f"s{iterations}-{epochs}.toml"
        p.write_text(PLANNER_SUITE.replace("ITERATIONS", str(iterations)).replace("epochs = 2", f"epochs = {epochs}"))
        s = load_suite_file(p)
        return {c.algorithm: configuration_key(module, c) for c in s.configurations(s.presets["smoke"], seeds)}

    base = keys()
    assert keys() == base and base["vin"] != base["calvin"]
    other = keys(iterations=30)
    assert other["vin"] == base["vin"] and other["calvin"] != base["calvin"]
    assert all(keys(epochs=3)[a] != base[a] for a in base)
    assert all(keys(seeds=(0, 1, 2))[a] != base[a] for a in base)


def test_versions_record_the_optional_baseline_packages_only_when_installed(monkeypatch):
    from importlib import metadata

    from jaxplan.runner import provenance

    real = metadata.version

    def version(name):
        if name == "torch":
            return "9.9.9"
        if name in ("stable-baselines3", "sb3-contrib"):
            raise metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(provenance.metadata, "version", version)
    v = provenance.versions()
    assert v["torch"] == "9.9.9"
    assert "stable-baselines3" not in v and "sb3-contrib" not in v
    assert v["jax"] == real("jax")


def test_git_dirty_counts_untracked_code_but_not_other_files(tmp_path):
    from jaxplan.runner.provenance import git_commit

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "a.py").write_text("x = 1\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
    assert git_commit(tmp_path)["git_dirty"] is False
    (tmp_path / "notes.txt").write_text("scratch")  # not code: still clean
    assert git_commit(tmp_path)["git_dirty"] is False
    (tmp_path / "envs" / "b.py").write_text("y = 2\n")  # untracked code a run could import
    assert git_commit(tmp_path)["git_dirty"] is True
    (tmp_path / "envs" / "b.py").unlink()
    (tmp_path / "envs" / "a.py").write_text("x = 2\n")
    assert git_commit(tmp_path)["git_dirty"] is True


@pytest.mark.slow
def test_set_overrides_a_preset_option_and_keys_resume_by_it(suite_file, tmp_path):
    """--set KEY=VALUE replaces a preset option for the run: recorded in the provenance, and
    part of each configuration's resume key (a run with another value redoes everything)."""
    out = tmp_path / "out"
    r = _cli("bench", str(suite_file), "--out", str(out), "--set", "steps=3", JAXPLAN_TEST_CRASH_AT="momentum/easy/a")
    assert r.returncode == 130, r.stderr
    r = _cli("bench", str(suite_file), "--out", str(out), "--set", "steps=4")
    assert r.returncode == 0 and "already done" not in r.stderr, r.stderr
    doc = json.loads((out / "fixture" / "smoke" / "results.json").read_text())
    assert doc["provenance"]["preset_options"]["steps"] == 4
    four = [rec["metrics"] for rec in doc["records"]]
    (suite_file.parent / "four.toml").write_text(suite_file.read_text().replace("steps = 10", "steps = 4"))
    assert four == [rec["metrics"] for rec in _run(suite_file.parent / "four.toml", tmp_path / "toml")["records"]]
    for bad, message in ((["--set", "steps"], "--set takes KEY=VALUE"), (["--set", "steps=-2"], "option steps must be")):
        r = _cli("bench", str(suite_file), "--out", str(tmp_path / "bad"), *bad)
        assert r.returncode == 2 and message in r.stderr.strip().splitlines()[-1] and "Traceback" not in r.stderr


def test_layered_options_apply_setting_then_algorithm_then_both_and_name_bad_tables():
    from jaxplan.errors import ConfigError
    from jaxplan.runner.api import Configuration

    options = {"epochs": 1, "lr": 0.1, "easy": {"epochs": 2, "lr": 0.2}, "sgd": {"epochs": 3, "hard": {"epochs": 5}},
               "momentum": {"epochs": 4}}
    cfg = lambda alg, setting, opts=options: Configuration("s", "p", alg, setting, "a", (0,), opts)
    assert cfg("sgd", "easy").layered_options(["sgd", "momentum"], ["easy", "hard"]) == {"epochs": 3, "lr": 0.2}
    assert cfg("sgd", "hard").layered_options(["sgd", "momentum"], ["easy", "hard"]) == {"epochs": 5, "lr": 0.1}
    assert cfg("momentum", "hard").layered_options(["sgd", "momentum"], ["easy", "hard"]) == {"epochs": 4, "lr": 0.1}
    with pytest.raises(ConfigError, match=r"option table \[adam\] must be named after a planner or a setting"):
        cfg("sgd", "easy", {**options, "adam": {}}).layered_options(["sgd", "momentum"], ["easy", "hard"])
    with pytest.raises(ConfigError, match=r"option table \[sgd.medium\] must be named after a setting"):
        cfg("sgd", "easy", {"sgd": {"medium": {}}}).layered_options(["sgd", "momentum"], ["easy", "hard"])
