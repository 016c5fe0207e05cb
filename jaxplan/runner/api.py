"""The seam between the runner and a suite's code.

A suite is a TOML file in ``benchmarks/`` that names a Python module (``module = ...``).
That module implements::

    ALGORITHMS: tuple[str, ...]   # allowed names, used to validate suite files
    SETTINGS: tuple[str, ...]
    VARIANTS: tuple[str, ...]

    def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult: ...

and optionally ``write_artifacts(records, out_dir, preset_name, options[, extras])``
(figures; ``extras`` maps configuration labels to ConfigurationResult.extras) and
``format_table(records, suite, preset_name) -> str`` (a custom table.md),
``profile_scores(records, suite) -> ({algorithm: [per-task scores]}, x label)`` (what the
performance profile plots; default: the table metric per setting and variant) and
``validate_configuration(cfg)`` (raise ConfigError for bad options before anything runs).
All but the last also run in ``jaxplan report`` (jaxplan.runner.report), from results.json
alone, so they may use only the records, options and extras. A suite that saves its
trained models (``jaxplan.runner.models``, into ``ctx.out_dir``) also defines
``evaluate_saved(run_dir, label, *, cache_dir, episodes_seed) -> {"seeds", "metric",
"values", "episodes"}`` and ``render_saved(run_dir, label, out_dir, *, cache_dir,
episodes_seed) -> [paths written]`` (``jaxplan evaluate`` and ``jaxplan render``).

``run_configuration`` trains/measures one (algorithm, setting, variant) for all of
``cfg.seeds`` at once, normally through ``ctx.run_seeds(train, cfg.seeds,
seed_batch=cfg.seed_batch)``, which vmaps ``train(key) -> metrics`` over the seeds (in
batches of ``cfg.seed_batch``), shards them over the local devices, compiles once and
reports compile and run seconds separately.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence


@dataclass(frozen=True)
class Configuration:
    """One cell of a suite's sweep; ``options`` are the preset's free-form settings."""

    suite: str
    preset: str
    algorithm: str
    setting: str
    variant: str
    seeds: tuple[int, ...]
    options: Mapping[str, Any] = field(default_factory=dict)
    # How many seeds one compiled program runs at a time (None: all of them); a seed's
    # numbers depend on it (jaxplan.runner.seeds.map_seed_batches), so it is the preset's.
    seed_batch: int | None = None

    @property
    def label(self) -> str:
        return f"{self.algorithm}/{self.setting}/{self.variant}"

    def layered_options(self, algorithms: Sequence[str], settings: Sequence[str]) -> dict[str, Any]:
        """The preset options with the sub-tables of this configuration applied over them, in
        order: ``[SETTING]``, ``[ALGORITHM]``, ``[ALGORITHM.SETTING]``. A sub-table named after
        neither one of ``algorithms`` nor one of ``settings`` (or, inside an algorithm's, not a
        setting) is a ConfigError."""
        from jaxplan.errors import ConfigError

        def plain(table: Mapping[str, Any], allowed: Sequence[str], where: str) -> dict[str, Any]:
            out = {}
            for k, v in table.items():
                if not isinstance(v, Mapping):
                    out[k] = v
                elif k not in allowed:
                    raise ConfigError(f"{self.suite}: option table [{where}{k}] must be named after "
                                      f"{'a planner or a setting' if not where else 'a setting'} ({', '.join(allowed)})")
            return out

        own = self.options.get(self.algorithm, {})
        merged = plain(self.options, tuple(algorithms) + tuple(settings), "")
        merged.update(self.options.get(self.setting, {}))
        merged.update(plain(own, tuple(settings), f"{self.algorithm}."))
        merged.update(own.get(self.setting, {}))
        return merged


@dataclass
class SeedRun:
    """What ``RunContext.run_seeds`` returns: outputs stacked over seeds (NumPy)."""

    outputs: Any
    compile_seconds: float
    run_seconds: float


@dataclass
class ConfigurationResult:
    """Per-seed metrics (one dict of numbers per seed, in ``cfg.seeds`` order)."""

    metrics: Sequence[Mapping[str, float]]
    compile_seconds: float
    run_seconds: float
    # Anything else worth keeping (learning curves, ...): JSON-serialisable, stored in
    # results.json under "extras" keyed by the configuration label.
    extras: Mapping[str, Any] = field(default_factory=dict)


class RunContext(Protocol):
    out_dir: Any  # pathlib.Path of this suite's results folder
    cache_dir: Any  # pathlib.Path for datasets and checkpoints
    fresh: bool  # the run was asked to start over (--fresh): ignore saved mid-configuration checkpoints
    segment: Mapping[str, Any]  # this invocation's summary (jaxplan.runner.provenance.segment), for checkpoints

    def run_seeds(self, train: Callable[[Any], Any], seeds: Sequence[int], repeats: int = 1,
                  seed_batch: int | None = None) -> SeedRun: ...

    def progress(self, message: str) -> None: ...
