"""The functional environment API every jaxplan environment implements (gymnax 1.0 style).

An environment object holds no mutable state: it is a namespace of pure functions.

    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

``state`` and ``params`` are ``flax.struct`` dataclasses (pytrees), so both can be
``jax.vmap``-ed (params too: a sweep may vmap over physics constants or level banks).
Static settings (sizes, modes) are fields marked ``pytree_node=False``. ``step`` does not
reset: auto-reset is a wrapper (``envs.wrappers.AutoReset``), applied once for all envs.

``terminated`` means the MDP reached a terminal state (no bootstrap); ``truncated`` means
the episode was cut by a time limit (bootstrap from the next observation).
"""

from __future__ import annotations

from typing import Any, Generic, TypeVar

import jax
import numpy as np
from flax import struct

from envs.spaces import Space

TState = TypeVar("TState")
TParams = TypeVar("TParams")
PyTree = Any
StepResult = tuple[PyTree, Any, jax.Array, jax.Array, jax.Array, dict[str, Any]]


@struct.dataclass
class EnvParams:
    """Base class for environment parameters (episode limit shared by all envs)."""

    max_steps: int = struct.field(pytree_node=False, default=200)


class Environment(Generic[TState, TParams]):
    """Base class: subclasses implement ``reset``, ``step``, spaces and ``render``."""

    name: str = "Environment"

    @property
    def default_params(self) -> TParams:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self, key: jax.Array, params: TParams) -> tuple[PyTree, TState]:
        raise NotImplementedError

    def step(
        self, key: jax.Array, state: TState, action: jax.Array, params: TParams
    ) -> StepResult:
        raise NotImplementedError

    #: True when ``get_obs(state, params)`` gives the observation of a state (gymnax's
    #: ``get_obs``), exactly what ``reset`` and ``step`` return: ``envs.wrappers.AutoReset``
    #: then builds one observation, from the state it keeps, instead of building the step's
    #: and the reset's and selecting between them. Wrappers inherit False (the inner
    #: environment's observation need not be the wrapper's).
    observation_from_state: bool = False

    #: False when ``step`` never reads its key (deterministic transitions):
    #: ``envs.wrappers.AutoReset`` then hands the key to ``reset`` whole instead of
    #: splitting it (a threefry evaluation per environment and step). Wrappers inherit True.
    step_uses_key: bool = True

    def reset_reusing(self, key: jax.Array, state: TState, params: TParams) -> tuple[PyTree, TState]:
        """``reset(key, params)``, allowed to hand back buffers of ``state`` (a finished
        episode's) whose contents cannot change the new episode, so that ``envs.wrappers.AutoReset``
        selecting between the reset and the stepped state leaves them in place instead of
        rewriting them. Everything it returns must behave as ``reset``'s does: the same
        observations, rewards and episode ends from here on (``envs.testing.check_env``
        compares them). Default: ``reset``."""
        return self.reset(key, params)

    def get_obs(self, state: TState, params: TParams) -> PyTree:
        """The observation of ``state``, where ``observation_from_state`` is True."""
        raise NotImplementedError

    def observation_space(self, params: TParams) -> Space:
        raise NotImplementedError

    def action_space(self, params: TParams) -> Space:
        raise NotImplementedError

    def render(self, state: TState, params: TParams) -> np.ndarray:
        """An RGB image, uint8 of shape (H, W, 3), of one (unbatched) state."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"
