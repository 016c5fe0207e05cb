"""The results.json schema every suite writes (issue: chassis), checked by the tests."""

from __future__ import annotations

import math
from typing import Any

PROVENANCE_KEYS = {"git_commit", "versions", "device", "compile_seconds", "run_seconds", "seeds", "seed_batch", "command"}


def check_results(doc: dict[str, Any], suite: str, preset: str) -> None:
    assert doc["suite"] == suite and doc["preset"] == preset
    prov = doc["provenance"]
    missing = PROVENANCE_KEYS - set(prov)
    assert not missing, f"provenance lacks {missing}"
    assert isinstance(prov["versions"].get("jax"), str)
    assert prov["compile_seconds"] >= 0 and prov["run_seconds"] > 0
    assert doc["records"], "no records"
    for r in doc["records"]:
        assert {"algorithm", "setting", "variant", "seed", "metrics"} <= set(r)
        assert isinstance(r["seed"], int)
        assert r["metrics"], "empty metrics"
        for name, v in r["metrics"].items():
            assert v is None or (isinstance(v, (int, float)) and math.isfinite(v)), (name, v)


def matching(doc: dict[str, Any], check: dict[str, Any]) -> list[float]:
    return [
        r["metrics"][check["metric"]]
        for r in doc["records"]
        if all(r[k] == check[k] for k in ("algorithm", "setting", "variant") if k in check)
        and r["metrics"].get(check["metric"]) is not None
    ]
