"""Environment registry: ``make(name, **kwargs) -> (env, params)``.

Factories are stored as ``"module:attribute"`` strings and imported on first ``make``, so
importing this module imports no environment (and tolerates modules not written yet).

A factory is a callable (usually the environment class) that returns an environment, or
an ``(env, params)`` pair. ``make`` splits its keyword arguments: those the factory's
signature accepts go to the factory; the others must name fields of the resulting params
dataclass and are applied with ``params.replace(...)``. Anything else is a ``UserError``
that lists the allowed keywords.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Union

from jaxplan.errors import UserError

Factory = Union[str, Callable[..., Any]]


@dataclass(frozen=True)
class _Entry:
    factory: Factory
    defaults: dict[str, Any] = field(default_factory=dict)


_REGISTRY: dict[str, _Entry] = {}


def register(name: str, factory: Factory, /, *, overwrite: bool = False, **defaults: Any) -> None:
    """Register ``name``; ``factory`` is a callable or a lazy ``"module:attribute"`` string.

    ``defaults`` are keyword arguments ``make`` passes unless the caller overrides them.
    """
    if not overwrite and name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered (pass overwrite=True)")
    if isinstance(factory, str) and factory.count(":") != 1:
        raise ValueError(f"a lazy factory must look like 'module:attribute', got {factory!r}")
    _REGISTRY[name] = _Entry(factory, dict(defaults))


def names() -> tuple[str, ...]:
    """All registered environment names, sorted."""
    return tuple(sorted(_REGISTRY))


def _entry(name: str) -> _Entry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UserError(
            f"unknown environment {name!r}; allowed: {', '.join(names())}"
        ) from None


def _resolve(name: str, factory: Factory) -> Callable[..., Any]:
    if callable(factory):
        return factory
    module_name, attribute = factory.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise UserError(
            f"environment {name!r} needs module {module_name!r}, which cannot be imported: {error}"
        ) from error
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise UserError(f"environment {name!r}: {module_name} has no {attribute!r}") from None


def _accepted_keywords(factory: Callable[..., Any]) -> tuple[set[str], bool]:
    """(named keyword parameters, whether it takes ``**kwargs``)."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature: pass everything
        return set(), True
    takes_var_keyword = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)
    named = {
        p.name
        for p in parameters
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }
    return named, takes_var_keyword


def make(name: str, **kwargs: Any) -> tuple[Any, Any]:
    """Build the environment ``name``; returns ``(env, params)``."""
    entry = _entry(name)
    factory = _resolve(name, entry.factory)
    kwargs = {**entry.defaults, **kwargs}
    named, takes_var_keyword = _accepted_keywords(factory)
    if takes_var_keyword:
        factory_kwargs, params_kwargs = kwargs, {}
    else:
        factory_kwargs = {k: v for k, v in kwargs.items() if k in named}
        params_kwargs = {k: v for k, v in kwargs.items() if k not in named}
    built = factory(**factory_kwargs)
    env, params = built if isinstance(built, tuple) else (built, built.default_params)
    if params_kwargs:
        params_fields = (
            {f.name for f in dataclasses.fields(params)} if dataclasses.is_dataclass(params) else set()
        )
        unknown = sorted(set(params_kwargs) - params_fields)
        if unknown:
            allowed = sorted(named | params_fields)
            raise UserError(
                f"environment {name!r} does not take {', '.join(unknown)}; "
                f"allowed keywords: {', '.join(allowed) or '(none)'}"
            )
        params = params.replace(**params_kwargs)
    return env, params


# Built-in environments (lazy: the modules are imported on first ``make``).
register("Maze-v0", "envs.navigation:NavigationEnv", mode="fully-observable")
register("MazePartial-v0", "envs.navigation:NavigationEnv", mode="partially-observable")
register("MazeEmbodied-v0", "envs.navigation:NavigationEnv", mode="embodied")
register("Corridor-v0", "envs.corridor:Corridor", length=10)
register("CartPole-v1", "envs.cartpole:CartPole")
register("Maze3D-v0", "envs.maze3d:Maze3D", size=3)  # first-person 3D mazes (envs/maze3d.py)
# Gymnasium's v5 MuJoCo locomotion tasks stepped with MJX (envs/mjx); make() passes
# Gymnasium's constructor keywords (reset_noise_scale, ctrl_cost_weight, ...) through.
for _task in ("Ant", "HalfCheetah", "Hopper", "Humanoid", "Reacher", "Swimmer", "Walker2d"):
    register(f"{_task}-v5", "envs.mjx:make_task", name=f"{_task}-v5")
del _task
