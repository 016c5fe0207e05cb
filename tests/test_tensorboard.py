"""--tensorboard: the learning curves as TensorBoard event files, read back independently."""

from __future__ import annotations

import csv
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tensorboardX.proto import event_pb2

from conftest import REPO, cli_env


def read_events(path: Path):
    """(tag, step, value) of every scalar in one event file: TFRecord framing (length,
    its CRC, the serialized Event, its CRC), parsed here rather than by TensorBoard."""
    data = path.read_bytes()
    out, i = [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i:i + 8])
        event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
        i += 12 + n + 4
        for v in event.summary.value:
            out.append((v.tag, event.step, v.simple_value))
    return out


@pytest.mark.slow
def test_tensorboard_runs_hold_every_curves_csv_point(tmp_path):
    folder = tmp_path / "soap-classic"
    folder.mkdir()
    shutil.copy(REPO / "results" / "soap-classic" / "results.json", folder / "results.json")
    r = subprocess.run([sys.executable, "-m", "jaxplan", "report", str(folder), "--tensorboard", str(tmp_path / "tb")],
                       capture_output=True, text=True, env=cli_env(), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with open(REPO / "results" / "soap-classic" / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    expected = {}
    for row in rows:
        run = (row["suite"], row["algorithm"], row["setting"], row["variant"], f"seed-{row['seed']}")
        expected.setdefault(run, set()).add((row["metric"], int(row["step"]), float(np.float32(float(row["value"])))))
    found = {}
    for events in (tmp_path / "tb").rglob("events.out.tfevents.*"):
        parts = events.parent.relative_to(tmp_path / "tb").parts  # SUITE/PRESET/ALG/SETTING/VARIANT/seed-N
        assert len(parts) == 6, parts
        run = (parts[0], *parts[2:])
        found.setdefault(run, set()).update((t, s, float(v)) for t, s, v in read_events(events))
    assert found == expected and len(found) > 1
    assert f"{sum(len(v) for v in expected.values())} curve points of {len(expected)} runs" in r.stdout


def test_a_tensorboard_path_that_is_a_file_is_one_line_exit_2(tmp_path):
    (tmp_path / "file").write_text("x")
    r = subprocess.run([sys.executable, "-m", "jaxplan", "report", str(REPO / "results" / "soap-classic"),
                        "--tensorboard", str(tmp_path / "file")], capture_output=True, text=True, env=cli_env(), timeout=300)
    assert r.returncode == 2 and "exists and is not a folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1
