"""Saved models: what a run trained, kept per configuration beside its results.

``RUN/models/LABEL/`` (LABEL the configuration's ``algorithm/setting/variant`` with ``__``
for ``/``) holds one ``orbax-checkpoint`` of the configuration's model tree, every leaf
stacked over its seeds (leading axis, in ``meta.json``'s ``seeds`` order), and
``meta.json`` (the configuration: suite, preset, label, seeds, options, seed batch). What the tree holds is the suite's: the agents keep
their final parameters, optimiser state, observation statistics and the evaluation key;
the planners their selected and final parameters and optimiser state.

Loading takes the tree the suite's model has (``template``: arrays or
``jax.ShapeDtypeStruct``s, with the seed axis) and fails with one line when the saved tree
differs from it in structure, shape or dtype. Models are large and machine-made, so
``models/`` folders are not committed (``.gitignore``): they live where the run ran.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

from jaxplan.errors import UserError
from jaxplan.runner.api import Configuration

MODELS = "models"
META = "meta.json"
TREE = "tree"


def configuration_meta(cfg: Configuration) -> dict[str, Any]:
    """What ``configuration_of`` rebuilds ``cfg`` from (JSON-ready)."""
    return {"suite": cfg.suite, "preset": cfg.preset, "algorithm": cfg.algorithm, "setting": cfg.setting,
            "variant": cfg.variant, "seeds": [int(s) for s in cfg.seeds], "options": dict(cfg.options),
            "seed_batch": cfg.seed_batch}


def configuration_of(meta: Mapping[str, Any]) -> Configuration:
    """The configuration whose models ``meta`` (``configuration_meta``) describes."""
    return Configuration(suite=meta["suite"], preset=meta["preset"], algorithm=meta["algorithm"],
                         setting=meta["setting"], variant=meta["variant"], seeds=tuple(meta["seeds"]),
                         options=meta["options"], seed_batch=meta.get("seed_batch"))


def model_dir(run_dir: Path, label: str) -> Path:
    return Path(run_dir) / MODELS / label.replace("/", "__")


def write_tree(folder: Path, tree: Any, meta: Mapping[str, Any]) -> Path:
    """``folder`` = an orbax checkpoint of ``tree`` (``tree/``) and ``meta`` (``meta.json``),
    replacing an earlier one whole: written beside it, then renamed into place. The
    planners' resume checkpoints are written this way too."""
    import orbax.checkpoint as ocp

    final = Path(folder)
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = final.with_name(final.name + ".writing")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save((staging / TREE).resolve(), jax.tree.map(np.asarray, tree))
    checkpointer.wait_until_finished()
    (staging / META).write_text(json.dumps(meta, indent=1, sort_keys=True))
    old = final.with_name(final.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    staging.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def save_models(run_dir: Path, label: str, tree: Any, meta: Mapping[str, Any]) -> Path:
    """Write ``tree`` (leaves stacked over seeds) and ``meta`` as ``RUN/models/LABEL``."""
    return write_tree(model_dir(run_dir, label), tree, {"label": label, **meta})


def saved_labels(run_dir: Path) -> list[str]:
    """Labels of the configurations with saved models in ``run_dir``, sorted."""
    folder = Path(run_dir) / MODELS
    if not folder.is_dir():
        return []
    return sorted(json.loads((p / META).read_text())["label"] for p in folder.iterdir()
                  if (p / META).is_file() and (p / TREE).is_dir())


def load_meta(run_dir: Path, label: str) -> dict[str, Any]:
    path = model_dir(run_dir, label) / META
    if not path.is_file():
        raise UserError(f"{run_dir}: no saved model of {label} (models/ holds: "
                        f"{', '.join(saved_labels(run_dir)) or 'none'})")
    return json.loads(path.read_text())


def _leaf_table(tree: Any) -> dict[tuple[str, ...], tuple[tuple[int, ...], np.dtype]]:
    """{path: (shape, dtype)} of a tree's arrays, a path's parts as plain strings (dict keys,
    attribute names and sequence indices alike: orbax stores tuples and named tuples as
    lists and dicts)."""
    def part(k: Any) -> str:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                return str(getattr(k, attr))
        return str(k)

    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape") and hasattr(x, "dtype"))[0]
    return {tuple(part(k) for k in path): (tuple(x.shape), np.dtype(x.dtype)) for path, x in leaves}


def read_tree(folder: Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """(tree in ``template``'s structure, meta) of a ``write_tree`` folder; UserError when
    it is missing or unreadable, or when the saved tree's structure, shapes or dtypes are
    not the template's."""
    import orbax.checkpoint as ocp

    path = (Path(folder) / TREE).resolve()
    checkpointer = ocp.StandardCheckpointer()
    try:
        meta = json.loads((Path(folder) / META).read_text())
        saved = _leaf_table(checkpointer.metadata(path).item_metadata.tree)
    except (OSError, ValueError) as e:
        raise UserError(f"{folder} is not a readable saved tree ({str(e).splitlines()[0][:200]})") from None
    wanted = _leaf_table(template)
    for where in sorted(set(saved) | set(wanted)):
        if saved.get(where) != wanted.get(where):
            def show(x):
                return "absent" if x is None else f"{x[1]}{list(x[0])}"
            raise UserError(f"{path}: the saved tree is not this model's: {'/'.join(where)} is {show(saved.get(where))} "
                            f"there and {show(wanted.get(where))} here")
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.dtype(x.dtype)), template)
    return checkpointer.restore(path, abstract), meta


def load_models(run_dir: Path, label: str, template: Any) -> Any:
    """The saved tree of ``label`` in ``template``'s structure (``read_tree``)."""
    load_meta(run_dir, label)
    return read_tree(model_dir(run_dir, label), template)[0]
