"""Saved models (jaxplan.runner.models) and the CLI that uses them: ``jaxplan evaluate``
gives back a run's recorded numbers from its saved agents, ``jaxplan render`` writes an
episode video, and bad input is one line with exit status 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import optax
import pytest

from conftest import REPO, cli_here
from jaxplan.errors import UserError
from jaxplan.runner.models import load_models, model_dir, save_models, saved_labels


def _tree():
    params = {"dense": {"kernel": np.arange(12, dtype=np.float32).reshape(2, 2, 3), "bias": np.ones((2, 3), np.float32)}}
    return {"params": params, "opt_state": optax.adam(1e-3).init(params), "key": np.arange(4, dtype=np.uint32).reshape(2, 2)}


def test_a_saved_tree_loads_back_in_the_models_structure(tmp_path):
    tree = _tree()
    save_models(tmp_path, "soap/corridor-3/default", tree, {"seeds": [0, 1]})
    save_models(tmp_path, "soap/corridor-3/default", tree, {"seeds": [0, 1]})  # replaced whole
    assert saved_labels(tmp_path) == ["soap/corridor-3/default"]
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["soap__corridor-3__default"]
    back = load_models(tmp_path, "soap/corridor-3/default", tree)
    assert type(back["opt_state"][0]) is type(tree["opt_state"][0])  # optax's state, not a dict
    np.testing.assert_array_equal(back["params"]["dense"]["kernel"], tree["params"]["dense"]["kernel"])
    np.testing.assert_array_equal(back["key"], tree["key"])


def test_a_run_folder_given_relative_to_the_working_directory_saves_and_loads(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # jaxplan bench's default --out is the relative results/
    save_models(Path("results") / "suite", "a/b/c", _tree(), {"seeds": [0, 1]})
    back = load_models(Path("results") / "suite", "a/b/c", _tree())
    np.testing.assert_array_equal(back["key"], _tree()["key"])


@pytest.mark.parametrize("change", ["shape", "dtype", "structure"])
def test_loading_a_tree_that_is_not_the_models_fails_with_one_line(tmp_path, change):
    save_models(tmp_path, "ppo/x/default", _tree(), {"seeds": [0, 1]})
    other = _tree()
    if change == "shape":
        other["params"]["dense"]["bias"] = np.ones((2, 4), np.float32)
    elif change == "dtype":
        other["key"] = other["key"].astype(np.int32)
    else:
        other["params"]["extra"] = np.zeros((2,), np.float32)
    with pytest.raises(UserError) as e:
        load_models(tmp_path, "ppo/x/default", other)
    assert "\n" not in str(e.value) and str(model_dir(tmp_path, "ppo/x/default")) in str(e.value)
    with pytest.raises(UserError, match="no saved model of ppo/y/default"):
        load_models(tmp_path, "ppo/y/default", other)


@pytest.fixture
def committed_run(tmp_path) -> Path:
    """A committed result without its models (as a fresh clone has it)."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(REPO / "results" / "soap-corridor" / "results.json", run)
    return run


@pytest.mark.parametrize("args, message", [
    ([], "has no saved models"),
    (["--episodes-seed", "x"], "--episodes-seed must be a non-negative integer"),
])
@pytest.mark.parametrize("command", ["evaluate", "render"])
def test_evaluate_and_render_of_a_run_without_models_say_so(capsys, committed_run, command, args, message):
    status, out, err = cli_here(capsys, command, str(committed_run), *args)
    assert status == 2 and message in err and len(err.strip().splitlines()) == 1 and not out
    assert not (committed_run / "videos").exists()


def test_a_suite_without_saved_model_commands_says_so(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(REPO / "results" / "env-speed" / "results.json", run)  # a speed benchmark: nothing trained
    status, _, err = cli_here(capsys, "evaluate", str(run))
    assert status == 2 and "jaxplan evaluate does not serve suite env-speed" in err


SOAP_SUITE = '''
name = "soap-saved"
description = "one SOAP run whose model is saved"
module = "jaxplan.agents.suite"
[table]
metric = "return"
[presets.tiny]
seeds = 2
algorithms = ["soap"]
settings = ["corridor-3"]
variants = ["default"]
[presets.tiny.options]
total_steps = 1280
eval_envs = 8
'''


@pytest.mark.slow
def test_a_saved_soap_agent_is_evaluated_and_rendered_from_the_cli(capsys, tmp_path):
    suite = tmp_path / "soap-saved.toml"
    suite.write_text(SOAP_SUITE)
    out = tmp_path / "out"
    assert cli_here(capsys, "bench", str(suite), "--preset", "tiny", "--out", str(out), "--cache", str(tmp_path / "c"))[0] == 0
    run = out / "soap-saved"
    doc = json.loads((run / "results.json").read_text())
    recorded = [r["metrics"]["greedy_return"] for r in doc["records"]]

    status, text, err = cli_here(capsys, "evaluate", str(run), "--suite", str(suite))
    assert status == 0, err
    assert "soap/corridor-3/default" in text and "equal to the recorded values" in text
    assert f"seed 0: {recorded[0]:.4f}" in text and f"seed 1: {recorded[1]:.4f}" in text
    status, text, err = cli_here(capsys, "evaluate", str(run), "--suite", str(suite), "--episodes-seed", "7")
    assert status == 0 and "recorded" not in text

    status, text, err = cli_here(capsys, "render", str(run), "--suite", str(suite), "--config", "soap/corridor-3/default")
    assert status == 0, err
    video = run / "videos" / "soap__corridor-3__default.mp4"
    capture = cv2.VideoCapture(str(video))
    ok, frame = capture.read()
    frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    assert ok and frame.ndim == 3 and 1 <= frames <= 64  # one frame per step of a corridor episode
    status, _, err = cli_here(capsys, "render", str(run), "--suite", str(suite), "--config", "ppo/corridor-3/default")
    assert status == 2 and "saved: soap/corridor-3/default" in err


@pytest.mark.slow
def test_a_saved_calvin_planner_is_evaluated_and_rendered_from_the_cli(capsys, tmp_path):
    out, cache = tmp_path / "out", tmp_path / "cache"
    assert cli_here(capsys, "bench", "calvin-2d", "--preset", "smoke", "--out", str(out), "--cache", str(cache))[0] == 0
    run = out / "calvin-2d" / "smoke"
    recorded = json.loads((run / "results.json").read_text())["records"][0]["metrics"]["success"]
    assert recorded > 0  # the smoke run learns (its check), so equal numbers say something

    status, text, err = cli_here(capsys, "evaluate", str(run), "--cache", str(cache))
    assert status == 0, err
    assert f"seed 0: {recorded:.4f}" in text and "equal to the recorded values" in text
    status, _, err = cli_here(capsys, "evaluate", str(run), "--cache", str(cache), "--episodes-seed", "1")
    assert status == 2 and "--episodes-seed is for the RL agents' suites" in err

    status, text, err = cli_here(capsys, "render", str(run), "--cache", str(cache), "--out", str(tmp_path / "v"))
    assert status == 0, err
    name = "calvin__fully-observable__standard"
    assert cv2.imread(str(tmp_path / "v" / f"{name}.png")) is not None
    capture = cv2.VideoCapture(str(tmp_path / "v" / f"{name}.mp4"))
    assert capture.read()[0] and int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) >= 2  # the start and a step at least


@pytest.mark.slow
@pytest.mark.parametrize("suite_name, metric", [("vin-gridworld", "rollout_success"), ("gppn-protocol", "pct_success")])
def test_saved_gridworld_planners_are_evaluated_and_rendered_from_the_cli(capsys, tmp_path, suite_name, metric):
    out, cache = tmp_path / "out", tmp_path / "cache"
    assert cli_here(capsys, "bench", suite_name, "--preset", "smoke", "--out", str(out), "--cache", str(cache))[0] == 0
    run = out / suite_name / "smoke"
    records = json.loads((run / "results.json").read_text())["records"]
    recorded = {r["seed"]: r["metrics"][metric] for r in records}
    assert max(recorded.values()) > 0  # the smoke run learns, so equal numbers say something

    status, text, err = cli_here(capsys, "evaluate", str(run), "--cache", str(cache))
    assert status == 0, err
    assert f"{metric} " in text and f"seed 0: {recorded[0]:.4f}" in text and "equal to the recorded values" in text
    status, text, err = cli_here(capsys, "render", str(run), "--cache", str(cache), "--out", str(tmp_path / "v"))
    assert status == 0, err
    name = records[0]["algorithm"] + "__" + records[0]["setting"] + "__" + records[0]["variant"]
    assert cv2.imread(str(tmp_path / "v" / f"{name}.png")) is not None
    capture = cv2.VideoCapture(str(tmp_path / "v" / f"{name}.mp4"))
    assert capture.read()[0] and int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) >= 2  # the start and a move at least


def test_a_gridworld_walk_stops_at_the_target_or_an_illegal_move():
    from envs import grid
    from jaxplan.planners.saved_gridworld import walk

    walls = np.zeros((4, 4), bool)
    walls[1, 2] = True
    east = int(np.flatnonzero((grid.MOVES[:8] == (0, 1)).all(axis=1))[0])
    actions = np.full((4, 4), east)
    assert walk(walls, (0, 3), actions, (0, 0), 10, corner_rule=False) == [(0, 0), (0, 1), (0, 2), (0, 3)]
    assert walk(walls, (3, 3), actions, (1, 0), 10, corner_rule=False) == [(1, 0), (1, 1)]  # (1, 2) is a wall
    assert walk(walls, (3, 3), actions, (2, 0), 2, corner_rule=False) == [(2, 0), (2, 1), (2, 2)]  # the limit


CALVIN3D_SUITE = '''
name = "calvin-3d-saved"
description = "a tiny CALVIN + LPN and A2C on 3D mazes whose models are saved"
module = "jaxplan.planners.suite3d"
[table]
metric = "success"
[presets.tiny]
seeds = 2
configurations = [{algorithm = "calvin", setting = "maze-3x3", variant = "lpn"},
                  {algorithm = "a2c", setting = "maze-3x3", variant = "cnn"}]
[presets.tiny.options]
train_trajectories = 12
val_trajectories = 4
test_mazes = 4
epochs = 1
channels = [8, 8, 8, 4]
hidden = 8
iterations = 4
image_width = 16
image_height = 12
trajectories_per_batch = 3
samples_per_batch = 6
rollout_batch = 4
max_steps = 8
[presets.tiny.options.a2c]
total_steps = 320
n_envs = 4
image_width = 36
image_height = 36
'''


@pytest.mark.slow
def test_saved_3d_planners_and_baselines_are_evaluated_and_rendered_from_the_cli(capsys, tmp_path):
    from jaxplan.planners import saved3d

    suite = tmp_path / "calvin-3d-saved.toml"
    suite.write_text(CALVIN3D_SUITE)
    out, cache = tmp_path / "out", tmp_path / "cache"
    args = ("--suite", str(suite), "--cache", str(cache))
    assert cli_here(capsys, "bench", str(suite), "--preset", "tiny", "--out", str(out), "--cache", str(cache))[0] == 0
    run = out / "calvin-3d-saved"
    records = json.loads((run / "results.json").read_text())["records"]

    status, text, err = cli_here(capsys, "evaluate", str(run), *args)
    assert status == 0, err
    assert text.count("equal to the recorded values") == 2, text
    # Success on 4 mazes after one epoch is likely 0 for both seeds: progress, a float of
    # the same rollouts, says that they are the run's own.
    cfg, config, data, levels, model = saved3d.restore(run, "calvin/maze-3x3/lpn")
    ev = saved3d.rollouts(config, data, levels, model["best_params"], 2)
    recorded = [r["metrics"]["progress"] for r in records if r["algorithm"] == "calvin"]
    assert [float(x) for x in np.asarray(ev.progress)] == recorded
    status, _, err = cli_here(capsys, "evaluate", str(run), *args, "--config", "calvin/maze-3x3/lpn", "--episodes-seed", "1")
    assert status == 2 and "--episodes-seed is for the RL agents' suites" in err

    status, text, err = cli_here(capsys, "render", str(run), *args, "--out", str(tmp_path / "v"))
    assert status == 0, err
    assert cv2.imread(str(tmp_path / "v" / "calvin__maze-3x3__lpn.png")) is not None
    for name, most in (("calvin__maze-3x3__lpn", 9), ("a2c__maze-3x3__cnn", None)):
        capture = cv2.VideoCapture(str(tmp_path / "v" / f"{name}.mp4"))
        ok, frame = capture.read()
        frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        assert ok and frame.ndim == 3 and frames >= 2 and (most is None or frames <= most), (name, frames)
