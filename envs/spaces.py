"""Observation and action specs (Jumanji-style typed specs, gymnax-style sampling).

Each space can sample under jit, check membership, and convert itself to the matching
``gymnasium.spaces`` object for the Gymnasium adapter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


class Space:
    def sample(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def contains(self, x: Any) -> bool:
        raise NotImplementedError

    def to_gymnasium(self) -> Any:
        raise NotImplementedError


@dataclass(frozen=True)
class Discrete(Space):
    """Integers 0 .. n-1."""

    n: int
    dtype: Any = jnp.int32

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.n, dtype=self.dtype)

    def contains(self, x: Any) -> bool:
        x = np.asarray(x)
        return bool(x.shape == () and np.issubdtype(x.dtype, np.integer) and 0 <= x < self.n)

    def to_gymnasium(self) -> Any:
        import gymnasium

        return gymnasium.spaces.Discrete(self.n)


@dataclass(frozen=True)
class Box(Space):
    """A box [low, high] of a fixed shape and dtype."""

    low: Any
    high: Any
    shape: tuple[int, ...]
    dtype: Any = jnp.float32

    def sample(self, key: jax.Array) -> jax.Array:
        low = jnp.broadcast_to(jnp.asarray(self.low, jnp.float32), self.shape)
        high = jnp.broadcast_to(jnp.asarray(self.high, jnp.float32), self.shape)
        if jnp.issubdtype(self.dtype, jnp.integer):
            return jax.random.randint(key, self.shape, low.astype(jnp.int32), high.astype(jnp.int32) + 1).astype(self.dtype)
        # Unbounded dimensions sample from a standard normal.
        finite = jnp.isfinite(low) & jnp.isfinite(high)
        u = jax.random.uniform(key, self.shape)
        n = jax.random.normal(key, self.shape)
        x = jnp.where(finite, low + u * (jnp.where(finite, high, 1.0) - jnp.where(finite, low, 0.0)), n)
        return x.astype(self.dtype)

    def contains(self, x: Any) -> bool:
        x = np.asarray(x)
        if x.shape != tuple(self.shape):
            return False
        return bool(np.all(x >= np.asarray(self.low)) and np.all(x <= np.asarray(self.high)))

    def to_gymnasium(self) -> Any:
        import gymnasium

        dtype = np.dtype(self.dtype)
        low = np.broadcast_to(np.asarray(self.low, dtype=dtype), self.shape).copy()
        high = np.broadcast_to(np.asarray(self.high, dtype=dtype), self.shape).copy()
        return gymnasium.spaces.Box(low=low, high=high, shape=self.shape, dtype=dtype)


@dataclass(frozen=True)
class Dict(Space):
    """A mapping of named sub-spaces; observations are plain ``dict``s of arrays."""

    spaces: dict[str, Space] = field(default_factory=dict)

    def sample(self, key: jax.Array) -> dict[str, Any]:
        keys = jax.random.split(key, len(self.spaces))
        return {k: s.sample(kk) for (k, s), kk in zip(self.spaces.items(), keys)}

    def contains(self, x: Any) -> bool:
        return isinstance(x, dict) and set(x) == set(self.spaces) and all(
            s.contains(x[k]) for k, s in self.spaces.items()
        )

    def to_gymnasium(self) -> Any:
        import gymnasium

        return gymnasium.spaces.Dict({k: s.to_gymnasium() for k, s in self.spaces.items()})
