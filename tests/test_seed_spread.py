"""benchmarks/seed_spread.py: many seeds of one agent through the suites' code path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import seed_spread


def test_summary_counts_failures_and_disjoint_five_seed_means() -> None:
    returns = np.array([500, 500, 200, 500, 500, 500, 500, 500, 500, 500, 480.0])
    s = seed_spread.summary(returns, 475.0)
    assert s["failed_seeds"] == [2] and s["at_or_above_threshold"] == 10 and s["seeds"] == 11
    # blocks 0-4 and 5-9; seed 10 is left out of the 5-seed means
    assert s["five_seed_means"] == [440.0, 500.0] and s["five_seed_means_at_or_above_threshold"] == 1


@pytest.mark.slow
def test_cli_writes_per_seed_returns_and_rejects_bad_input(tmp_path: Path, capsys) -> None:
    assert seed_spread.main(["ppo", "cartpole", "--seeds", "3", "--threshold", "1", "--out", str(tmp_path)]) == 2
    assert not any(tmp_path.iterdir())
    assert seed_spread.main(["ppo", "corridor-3", "--seeds", "5", "--threshold", "0.5", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "soap-corridor" / "seed_spread_ppo_corridor-3.json").read_text())
    assert len(out["returns"]) == 5 and out["provenance"]["seeds"] == [0, 1, 2, 3, 4]
    # a memoryless agent on the corridor: returns in [-1, 1], none solves it
    assert all(-1.0 <= r <= 1.0 for r in out["returns"]) and out["return"]["at_or_above_threshold"] == 0
    assert seed_spread.main(["ppo", "nope", "--threshold", "1"]) == 2
    assert "unknown setting 'nope'" in capsys.readouterr().err
    assert seed_spread.main(["ppo", "corridor-3", "--variant", "authors", "--threshold", "1"]) == 2
    assert "ppo has no variant 'authors'" in capsys.readouterr().err
