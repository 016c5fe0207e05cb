"""Suite files: declarative TOML in ``benchmarks/`` (or any path) naming a module and presets.

A suite file::

    name = "env-speed"                  # must match the file name (env-speed.toml)
    description = "..."
    module = "benchmarks.env_speed"     # implements jaxplan.runner.api
    default = true                      # part of `jaxplan bench default` / `make bench`
    bench_preset = "cpu"                # the preset `default` runs
    [table]                             # what table.md shows
    metric = "steps_per_second"
    scale = 1.0                         # e.g. 100 to show fractions as %
    unit = ""
    intervals = true                    # false for timings: mean +- std, no comparison or profile
    better = "higher"                   # or "lower": the metric's direction (jaxplan.runner.report)
    [published.ALGORITHM.SETTING]       # published numbers, same units as the metric
    VARIANT = 0.99
    [published_normalised.ALGORITHM]    # the publication's own normalised scores, per setting;
    SETTING = 0.99                      # "mean": its average over all of them
    [[smoke.checks]]                    # asserted by the CI smoke test
    algorithm = "..."; setting = "..."; variant = "..."; metric = "..."; min = 1.0
    [presets.NAME]
    seeds = 3                           # count (seeds 0..n-1) or an explicit list
    seed_batch = 3                      # optional: seeds per compiled program (default:
                                        # the seed count); `--seeds N` keeps it, so seed i's
                                        # numbers do not change with N
    algorithms = [...]; settings = [...]; variants = [...]   # product of the three
    configurations = [{algorithm=..., setting=..., variant=...}]  # or an explicit list
    subfolder = "mjx"                   # optional: results under OUT/SUITE/mjx (smoke: "smoke")
    [presets.NAME.options]              # free-form options for the module
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Mapping

from jaxplan.errors import ConfigError, UserError
from jaxplan.runner.api import Configuration

BENCHMARKS_DIR = Path(__file__).resolve().parents[2] / "benchmarks"
KNOWN_KEYS = {"name", "description", "module", "default", "bench_preset", "table", "published",
              "published_normalised", "smoke", "presets"}
PRESET_KEYS = {"seeds", "seed_batch", "algorithms", "settings", "variants", "configurations", "options", "description", "subfolder"}


@dataclass(frozen=True)
class Preset:
    name: str
    seeds: tuple[int, ...]
    configurations: tuple[tuple[str, str, str], ...]
    options: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    subfolder: str = ""  # results go to OUT/SUITE/SUBFOLDER ("smoke" for the smoke preset)
    seed_batch: int | None = None  # seeds per compiled program (None: all; a suite file's default: its seed count)


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    module_name: str
    default: bool
    bench_preset: str
    table: Mapping[str, Any]
    published: Mapping[str, Any]
    smoke_checks: tuple[Mapping[str, Any], ...]
    presets: Mapping[str, Preset]
    path: Path
    published_normalised: Mapping[str, Any] = field(default_factory=dict)

    @property
    def module(self) -> ModuleType:
        try:
            return importlib.import_module(self.module_name)
        except ImportError as e:
            raise UserError(f"suite {self.name}: cannot import module {self.module_name!r}: {e}") from None

    def preset(self, name: str) -> Preset:
        if name not in self.presets:
            raise UserError(
                f"unknown preset {name!r} for suite {self.name}; allowed: {', '.join(self.presets)}"
            )
        return self.presets[name]

    def with_options(self, preset: str, overrides: Mapping[str, Any]) -> "Suite":
        """This suite with ``overrides`` set in preset ``preset``'s options: ``{"epochs": 3}``
        or, for an option sub-table (a planner's own options), ``{"calvin.epochs": 3}``. The
        options become the configurations' own, so a resumed run only reuses configurations
        finished with the same values; the suite module validates them as it does the TOML's."""
        p = self.preset(preset)
        options = {k: dict(v) if isinstance(v, Mapping) else v for k, v in p.options.items()}
        for key, value in overrides.items():
            table, dot, name = key.rpartition(".")
            if dot:
                sub = options.setdefault(table, {})
                if not isinstance(sub, dict):
                    raise UserError(f"--set {key}: option {table!r} of preset {preset} is a value, not a table")
                sub[name] = value
            else:
                options[key] = value
        presets = {**self.presets, preset: dataclasses.replace(p, options=options)}
        return dataclasses.replace(self, presets=presets)

    def configurations(self, preset: Preset, seeds: tuple[int, ...] | None = None) -> list[Configuration]:
        seeds = preset.seeds if seeds is None else seeds
        return [
            Configuration(self.name, preset.name, a, s, v, seeds, preset.options, preset.seed_batch)
            for a, s, v in preset.configurations
        ]

    def published_value(self, algorithm: str, setting: str, variant: str) -> float | None:
        node = self.published.get(algorithm, {}).get(setting)
        if isinstance(node, (int, float)):
            return float(node)
        if isinstance(node, Mapping):
            v = node.get(variant)
            return float(v) if isinstance(v, (int, float)) else None
        return None

    def published_normalised_value(self, algorithm: str, setting: str) -> float | None:
        """The publication's normalised score of ``algorithm`` on ``setting`` ("mean": its
        average over all of its settings)."""
        v = self.published_normalised.get(algorithm, {}).get(setting)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def suite_paths() -> dict[str, Path]:
    return {p.stem: p for p in sorted(BENCHMARKS_DIR.glob("*.toml"))}


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, bool):
        raise ConfigError(f"{where}: seeds must be a positive integer or a list of integers, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise ConfigError(f"{where}: seeds must be >= 1, got {value}")
        return tuple(range(value))
    if isinstance(value, list) and value and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value):
        if len(set(value)) != len(value):
            raise ConfigError(f"{where}: seeds must be distinct, got {value}")
        return tuple(value)
    raise ConfigError(f"{where}: seeds must be a positive integer or a list of non-negative integers, got {value!r}")


def _names(value: Any, where: str, allowed: tuple[str, ...] | None) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: must be a non-empty list of names, got {value!r}")
    if allowed is not None:
        bad = [v for v in value if v not in allowed]
        if bad:
            raise ConfigError(f"{where}: unknown {bad[0]!r}; allowed: {', '.join(allowed)}")
    return value


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def parse_suite(path: Path, data: Mapping[str, Any], check_module: bool = True) -> Suite:
    where = str(path)
    unknown = set(data) - KNOWN_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(KNOWN_KEYS))}")
    for key in ("name", "module"):
        if not isinstance(data.get(key), str) or not data[key]:
            raise ConfigError(f"{where}: missing string key {key!r}")
    name = data["name"]
    if path.parent == BENCHMARKS_DIR and path.stem != name:
        raise ConfigError(f"{where}: name {name!r} must match the file name {path.stem!r}")
    presets_data = data.get("presets")
    if not isinstance(presets_data, Mapping) or not presets_data:
        raise ConfigError(f"{where}: needs at least one [presets.NAME] table")

    allowed: dict[str, tuple[str, ...] | None] = {"algorithms": None, "settings": None, "variants": None}
    if check_module:
        try:
            module = importlib.import_module(data["module"])
        except ImportError as e:
            raise ConfigError(f"{where}: cannot import module {data['module']!r}: {e}") from None
        if not callable(getattr(module, "run_configuration", None)):
            raise ConfigError(f"{where}: module {data['module']!r} has no run_configuration(cfg, ctx)")
        allowed = {
            "algorithms": tuple(getattr(module, "ALGORITHMS", ())) or None,
            "settings": tuple(getattr(module, "SETTINGS", ())) or None,
            "variants": tuple(getattr(module, "VARIANTS", ())) or None,
        }

    presets: dict[str, Preset] = {}
    for pname, p in presets_data.items():
        pw = f"{where} [presets.{pname}]"
        if not isinstance(p, Mapping):
            raise ConfigError(f"{pw}: must be a table")
        bad = set(p) - PRESET_KEYS
        if bad:
            raise ConfigError(f"{pw}: unknown key {sorted(bad)[0]!r}; allowed: {', '.join(sorted(PRESET_KEYS))}")
        seeds = _seeds(p.get("seeds", 1), pw)
        seed_batch = p.get("seed_batch", len(seeds))
        if isinstance(seed_batch, bool) or not isinstance(seed_batch, int) or seed_batch < 1:
            raise ConfigError(f"{pw}: seed_batch must be a positive integer (seeds per compiled program), got {seed_batch!r}")
        if "configurations" in p:
            confs = []
            for c in p["configurations"]:
                if not isinstance(c, Mapping) or set(c) != {"algorithm", "setting", "variant"}:
                    raise ConfigError(f"{pw}: each configuration needs exactly algorithm, setting, variant")
                for key in ("algorithm", "setting", "variant"):
                    _names([c[key]], f"{pw} {key}", allowed[key + "s"])
                confs.append((c["algorithm"], c["setting"], c["variant"]))
        else:
            lists = [_names(p.get(k), f"{pw} {k}", allowed[k]) for k in ("algorithms", "settings", "variants")]
            confs = list(itertools.product(*lists))
        options = p.get("options", {})
        if not isinstance(options, Mapping):
            raise ConfigError(f"{pw}: options must be a table")
        subfolder = p.get("subfolder", "smoke" if pname == "smoke" else "")
        if not isinstance(subfolder, str) or not re.fullmatch(r"[A-Za-z0-9_.-]*", subfolder) or subfolder in (".", ".."):
            raise ConfigError(f"{pw}: subfolder must be a plain folder name (letters, digits, . _ -), got {subfolder!r}")
        presets[pname] = Preset(pname, seeds, tuple(confs), dict(options), str(p.get("description", "")), subfolder,
                                seed_batch)

    bench_preset = data.get("bench_preset", "smoke" if "smoke" in presets else next(iter(presets)))
    if bench_preset not in presets:
        raise ConfigError(f"{where}: bench_preset {bench_preset!r} is not a preset; allowed: {', '.join(presets)}")
    table = data.get("table", {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: [table] must be a table")
    if table.get("better", "higher") not in ("higher", "lower"):
        raise ConfigError(f"{where}: [table] better must be \"higher\" or \"lower\", got {table['better']!r}")
    if not isinstance(table.get("intervals", True), bool):
        raise ConfigError(f"{where}: [table] intervals must be true or false, got {table['intervals']!r}")
    published = data.get("published", {})
    if not isinstance(published, Mapping) or not all(
            isinstance(t, Mapping) and all(_is_number(v) or (isinstance(v, Mapping) and all(map(_is_number, v.values())))
                                           for v in t.values())
            for t in published.values()):
        raise ConfigError(f"{where}: [published.ALGORITHM] tables must map settings to numbers "
                          "(or to tables of variants and numbers)")
    normalised = data.get("published_normalised", {})
    if not isinstance(normalised, Mapping) or not all(
            isinstance(t, Mapping) and all(map(_is_number, t.values())) for t in normalised.values()):
        raise ConfigError(f"{where}: [published_normalised.ALGORITHM] tables must map settings to numbers")
    smoke = data.get("smoke", {})
    checks = tuple(smoke.get("checks", ())) if isinstance(smoke, Mapping) else ()
    for c in checks:
        if not isinstance(c, Mapping) or not {"metric"} <= set(c) or not ({"min", "max"} & set(c)):
            raise ConfigError(f"{where}: each [[smoke.checks]] needs metric and min or max")
    return Suite(
        name=name,
        description=str(data.get("description", "")),
        module_name=data["module"],
        default=bool(data.get("default", False)),
        bench_preset=bench_preset,
        table=dict(table),
        published=dict(published),
        smoke_checks=checks,
        presets=presets,
        path=path,
        published_normalised=dict(normalised),
    )


def load_suite_file(path: Path, check_module: bool = True) -> Suite:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise UserError(f"cannot read suite file {path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise UserError(f"suite file {path} is not UTF-8 text (byte {e.start}); TOML files are UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"suite file {path} is not valid TOML: {e}") from None
    return parse_suite(path, data, check_module=check_module)


def load_suite(name_or_path: str, check_module: bool = True) -> Suite:
    """A suite by name (a file in benchmarks/) or by path to a .toml file."""
    paths = suite_paths()
    if name_or_path in paths:
        return load_suite_file(paths[name_or_path], check_module)
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_suite_file(p, check_module)
    raise UserError(
        f"unknown suite {name_or_path!r}; allowed: {', '.join(list(paths) + ['default', 'all'])} or a path to a .toml file"
    )


def all_suites(check_module: bool = True) -> list[Suite]:
    return [load_suite_file(p, check_module) for p in suite_paths().values()]
