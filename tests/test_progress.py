"""Progress lines from inside a compiled, seed-vmapped training run (jaxplan.runner.progress)."""

from __future__ import annotations

import re

import jax
import numpy as np

from conftest import named_leaves
from jaxplan.agents import make_train, setting_config
from jaxplan.runner import progress
from jaxplan.runner.seeds import run_seeds


def test_a_training_run_reports_the_seed_mean_of_its_curve_and_the_same_numbers():
    # 12 updates of 64 steps; every update kept on the curve, so the curve is the reference.
    config = setting_config("ppo", "corridor-3", total_steps=12 * 64, curve_points=12)
    assert config.n_updates == 12 and config.rollout_size == 64
    train = make_train(config)
    lines: list[str] = []
    reported = run_seeds(train, [0, 1, 2], report=lines.append).outputs
    quiet = run_seeds(train, [0, 1, 2]).outputs

    every = -(-12 // progress.REPORTS)  # 2: after updates 2, 4, ..., 12
    assert len(lines) == 12 // every, lines
    curve = np.asarray(reported["curve_return"])  # (seeds, updates)
    for line, done in zip(lines, range(every, 13, every)):
        m = re.match(rf"update {done}/12 \(([\d,]+) of 768 steps, \d+%\): training return (\S+) \(mean of 3\)", line)
        assert m, line
        assert int(m[1].replace(",", "")) == done * 64
        np.testing.assert_allclose(float(m[2]), curve[:, done - 1].mean(), rtol=1e-3, atol=1e-6)
    # The callback never feeds back: the run's numbers are those of the run without it.
    for (name, x), (_, y) in zip(named_leaves(reported), named_leaves(quiet)):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_without_a_sink_the_program_has_no_callback():
    config = setting_config("ppo", "corridor-3", total_steps=2 * 64)
    key = jax.random.key(0)
    assert "debug_callback" not in str(jax.make_jaxpr(make_train(config))(key))
    with progress.reporting(lambda _: None, 1):
        assert "debug_callback" in str(jax.make_jaxpr(make_train(config))(key))


def test_a_seed_that_went_nan_is_said_in_the_line_and_left_out_of_its_mean():
    lines: list[str] = []
    with progress.reporting(lines.append, 3):
        sink = progress._SINK.get()
        for value in (1.0, float("nan"), 3.0):
            sink(np.asarray(4), np.asarray(value), total=10, steps_per_update=8, name="training return")
        for value in (float("nan"),) * 3:
            sink(np.asarray(9), np.asarray(value), total=10, steps_per_update=8, name="training return")
    assert lines[0].startswith("update 5/10 (40 of 80 steps, 50%): training return 2 (mean of 2); "
                               "1 of 3 seeds not finite (diverged), "), lines[0]
    assert "training return not finite; 3 of 3 seeds not finite (diverged)" in lines[1]
