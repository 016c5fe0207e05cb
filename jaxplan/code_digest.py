"""A digest of the source code that produces a cached artefact (a maze dataset, a planner's
training checkpoint).

It is part of the artefact's cache key: after a change to any of that code the cache is
not found, and the artefact is made again, instead of being reused silently.
"""

from __future__ import annotations

import hashlib
import importlib.util
from functools import lru_cache
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
# The native CPU kernels' sources: their gradients are part of what training computes.
NATIVE_SOURCES = tuple(sorted((PACKAGE_ROOT / "jaxplan" / "kernels" / "native").glob("*.[ch]*")))
# The value-iteration kernels, which the dataset experts' shortest paths and every planner run.
KERNEL_MODULES = ("jaxplan.kernels.grid", "jaxplan.kernels._engine", "jaxplan.kernels._native")


@lru_cache(maxsize=None)
def source_digest(modules: tuple[str, ...], files: tuple[Path, ...] = ()) -> str:
    """sha256 (first 16 hex digits) of the named modules' source files and of ``files``,
    each with its name, in sorted order. Computed once per process, as the code a process
    runs is the code it imported."""
    h = hashlib.sha256()
    paths = {name: Path(importlib.util.find_spec(name).origin) for name in modules}
    paths.update({str(p.relative_to(PACKAGE_ROOT)): Path(p) for p in files})
    for name in sorted(paths):
        h.update(name.encode() + b"\0" + paths[name].read_bytes() + b"\0")
    return h.hexdigest()[:16]
