"""Where a result came from: code version, packages, device, command, timings."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = (
    "jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "brax", "gymnasium",
    "opencv-python-headless", "jaxplan",
)
# baselines' optional environments (benchmarks/requirements-*.txt): recorded when installed
OPTIONAL_PACKAGES = ("torch", "stable-baselines3", "sb3-contrib", "miniworld", "pyglet")
REPO = Path(__file__).resolve().parents[2]


# Folders whose untracked (and not ignored) files are code a run may have imported.
CODE_FOLDERS = ("jaxplan", "envs", "benchmarks")


def git_commit(repo: Path = REPO) -> dict[str, Any]:
    """The checkout's HEAD and whether it differs from it: a tracked file changed, or an
    untracked file in ``CODE_FOLDERS``."""
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=repo, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no")) or bool(
            git("status", "--porcelain", "--untracked-files=all", "--", *CODE_FOLDERS))
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "unknown", "git_dirty": None}
    return {"git_commit": commit, "git_dirty": dirty}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    for p in OPTIONAL_PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            pass
    return out


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def device() -> dict[str, Any]:
    import jax

    devs = jax.devices()
    return {
        "platform": devs[0].platform,
        "device_kind": devs[0].device_kind,
        "device_count": len(devs),
        "process_count": jax.process_count(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        # Speed numbers depend on what else the machine was doing: 1-minute load average.
        "load_average_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        # CALVIN's 2D reverse pass on CPU: native (jaxplan.kernels._native) or XLA's form
        "native_cpu_kernels": native_kernels(),
        # The MuJoCo tasks' C backend: the FFI step or the Python callback (same numbers)
        "native_mujoco_step": native_mujoco_step(),
    }


def native_kernels() -> bool:
    from jaxplan.kernels import _native

    return _native.enabled()


def native_mujoco_step() -> bool:
    from jaxplan.kernels import _native

    return _native.turned_on() and _native.mujoco_library_current()


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def provenance(argv: list[str] | None = None) -> dict[str, Any]:
    return {
        **git_commit(),
        "versions": versions(),
        "device": device(),
        "command": " ".join(argv if argv is not None else sys.argv),
        "started": now(),
    }


def segment(prov: dict[str, Any]) -> dict[str, Any]:
    """What identifies one invocation among those that built a result (its resumed
    segments): when it started, the commit and dirty flag it ran, the machine (with whether
    the native CPU kernels ran: they change speed and float rounding), the command."""
    dev = prov.get("device", {})
    return {"started": prov.get("started"), "git_commit": prov.get("git_commit"), "git_dirty": prov.get("git_dirty"),
            "cpu": dev.get("cpu"), "device_kind": dev.get("device_kind"),
            "native_cpu_kernels": dev.get("native_cpu_kernels"), "native_mujoco_step": dev.get("native_mujoco_step"),
            "command": prov.get("command")}
