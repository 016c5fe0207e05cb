"""Small pure-function networks and action distributions shared by every agent.

Parameters are plain dicts of arrays (pytrees). Initialisation follows Stable Baselines 3:
orthogonal weights with per-layer gains (sqrt(2) hidden, 0.01 policy head, 1 value head)
and zero biases, or PyTorch's default U(-1/sqrt(fan_in), 1/sqrt(fan_in)) where SB3 turns
orthogonal init off (the recurrent baseline). Layers broadcast over leading axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.spaces import Box, Discrete, Space
from jaxplan.errors import ConfigError

Params = dict[str, Any]
SQRT2 = math.sqrt(2.0)


# --- layers -----------------------------------------------------------------------------

def dense_init(key: jax.Array, n_in: int, n_out: int, gain: float | None = SQRT2) -> Params:
    """Linear layer; ``gain`` is the orthogonal-init gain, ``None`` for PyTorch's default."""
    if gain is None:
        kw, kb = jax.random.split(key)
        bound = 1.0 / math.sqrt(n_in)
        return {
            "w": jax.random.uniform(kw, (n_in, n_out), jnp.float32, -bound, bound),
            "b": jax.random.uniform(kb, (n_out,), jnp.float32, -bound, bound),
        }
    return {"w": orthogonal(key, n_in, n_out, gain), "b": jnp.zeros((n_out,), jnp.float32)}


def orthogonal(key: jax.Array, n_in: int, n_out: int, gain: float = 1.0, iterations: int = 80) -> jax.Array:
    """A Haar-random (n_in, n_out) matrix with orthonormal columns or rows, times ``gain``.

    The distribution of PyTorch's ``orthogonal_`` (and ``jax.nn.initializers.orthogonal``),
    computed as the polar factor G (G^T G)^(-1/2) of a Gaussian G by Newton-Schulz
    iterations X <- 1.5 X - 0.5 X X^T X (matmuls only). It avoids LAPACK's QR, whose
    batched CPU kernel deadlocks in jaxlib 0.10.2 when several batched QRs run at once
    (``jax.vmap`` over >= 3 seeds).
    """
    rows, cols = max(n_in, n_out), min(n_in, n_out)
    g = jax.random.normal(key, (rows, cols), jnp.float32)
    x0 = g / jnp.linalg.norm(g)  # singular values in (0, 1]

    def newton_schulz(_, x):
        return 1.5 * x - 0.5 * x @ (x.T @ x)

    q = jax.lax.fori_loop(0, iterations, newton_schulz, x0)
    return gain * (q if n_in >= n_out else q.T)


def dense(p: Params, x: jax.Array) -> jax.Array:
    """y = x W + b over the last axis."""
    return x @ p["w"] + p["b"]


def mlp_init(key: jax.Array, n_in: int, sizes: Sequence[int], gain: float | None = SQRT2) -> list[Params]:
    keys = jax.random.split(key, max(len(sizes), 1))
    layers, d = [], n_in
    for k, n in zip(keys, sizes):
        layers.append(dense_init(k, d, n, gain))
        d = n
    return layers


def mlp(layers: Sequence[Params], x: jax.Array, activation: Callable = jnp.tanh) -> jax.Array:
    """SB3's MlpExtractor branch: activation after every layer (including the last)."""
    for p in layers:
        x = activation(dense(p, x))
    return x


def lstm_init(key: jax.Array, n_in: int, hidden: int) -> Params:
    """One LSTM cell, PyTorch's default init U(-1/sqrt(H), 1/sqrt(H)); gates i, f, g, o."""
    kw, kb = jax.random.split(key)
    bound = 1.0 / math.sqrt(hidden)
    return {
        "w": jax.random.uniform(kw, (n_in + hidden, 4 * hidden), jnp.float32, -bound, bound),
        "b": jax.random.uniform(kb, (4 * hidden,), jnp.float32, -bound, bound),
    }


def lstm_step(p: Params, carry: tuple[jax.Array, jax.Array], x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(h, c) -> (h', c'): c' = f c + i g, h' = o tanh(c') with [i f g o] = [x h] W + b."""
    h, c = carry
    z = jnp.concatenate([x, h], axis=-1) @ p["w"] + p["b"]
    i, f, g, o = jnp.split(z, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    h = jax.nn.sigmoid(o) * jnp.tanh(c)
    return h, c


# --- actions ------------------------------------------------------------------------------

@dataclass(frozen=True)
class ActionSpec:
    """Static description of an action space: ``n`` actions (discrete) or dimensions (box)."""

    discrete: bool
    n: int
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    @staticmethod
    def from_space(space: Space) -> "ActionSpec":
        if isinstance(space, Discrete):
            return ActionSpec(True, int(space.n))
        if isinstance(space, Box) and len(space.shape) == 1:
            low = np.broadcast_to(np.asarray(space.low, np.float32), space.shape)
            high = np.broadcast_to(np.asarray(space.high, np.float32), space.shape)
            return ActionSpec(False, int(space.shape[0]), tuple(map(float, low)), tuple(map(float, high)))
        raise ConfigError(f"agents support Discrete and 1-D Box action spaces, got {space!r}")

    @property
    def embed_dim(self) -> int:
        return self.n

    def embed(self, action: jax.Array) -> jax.Array:
        """One-hot for discrete actions, the action vector itself for continuous ones."""
        if self.discrete:
            return jax.nn.one_hot(action, self.n, dtype=jnp.float32)
        return action.astype(jnp.float32)

    def to_env(self, action: jax.Array) -> jax.Array:
        """Clip Gaussian samples into the box (the stored action stays unclipped, as SB3)."""
        if self.discrete:
            return action
        return jnp.clip(action, jnp.asarray(self.low), jnp.asarray(self.high))


def head_init(key: jax.Array, n_in: int, spec: ActionSpec, n_heads: int, gain: float | None = 0.01) -> Params:
    """Action head for ``n_heads`` sub-policies: logits (or means) Linear(n_in -> heads * n)."""
    p = {"dense": dense_init(key, n_in, n_heads * spec.n, gain)}
    if not spec.discrete:
        p["log_std"] = jnp.zeros((n_heads, spec.n), jnp.float32)  # SB3 log_std_init = 0
    return p


def head_apply(p: Params, latent: jax.Array, spec: ActionSpec, n_heads: int) -> jax.Array:
    """Distribution parameters of shape (..., n_heads, n): logits or Gaussian means."""
    out = dense(p["dense"], latent)
    return out.reshape(out.shape[:-1] + (n_heads, spec.n))


def log_prob(p: Params, dist: jax.Array, action: jax.Array, spec: ActionSpec) -> jax.Array:
    """log pi(action) under each head: (..., n_heads) for ``dist`` of shape (..., heads, n)."""
    if spec.discrete:
        logp = jax.nn.log_softmax(dist, axis=-1)
        idx = jnp.broadcast_to(action[..., None, None], logp.shape[:-1] + (1,)).astype(jnp.int32)
        return jnp.take_along_axis(logp, idx, axis=-1)[..., 0]
    log_std = p["log_std"]
    z = (action[..., None, :] - dist) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def entropy(p: Params, dist: jax.Array, spec: ActionSpec) -> jax.Array:
    """Entropy of each head: (..., n_heads)."""
    if spec.discrete:
        logp = jax.nn.log_softmax(dist, axis=-1)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    log_std = jnp.broadcast_to(p["log_std"], dist.shape)
    return jnp.sum(log_std + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


def sample_head(key: jax.Array, p: Params, dist: jax.Array, head: jax.Array, spec: ActionSpec) -> jax.Array:
    """Sample an action from head ``head`` of one (unbatched) ``dist`` of shape (heads, n)."""
    d = dist[head]
    if spec.discrete:
        return jax.random.categorical(key, d).astype(jnp.int32)
    return d + jnp.exp(p["log_std"][head]) * jax.random.normal(key, d.shape, jnp.float32)


def mode_head(dist: jax.Array, head: jax.Array, spec: ActionSpec) -> jax.Array:
    """The most likely action of head ``head`` (argmax logits or the mean)."""
    d = dist[head]
    return jnp.argmax(d).astype(jnp.int32) if spec.discrete else d


def flatten_obs(obs: jax.Array) -> jax.Array:
    """SB3's FlattenExtractor for one observation: float32, one axis."""
    return jnp.asarray(obs, jnp.float32).reshape(-1)
