"""Small pure-function networks and action distributions shared by every agent.

Parameters are plain dicts of arrays (pytrees). Initialisation follows Stable Baselines 3:
orthogonal weights with per-layer gains (sqrt(2) hidden, 0.01 policy head, 1 value head)
and zero biases, or PyTorch's default U(-1/sqrt(fan_in), 1/sqrt(fan_in)) where SB3 turns
orthogonal init off (the recurrent baseline, and ``TrainConfig.ortho_init`` False: SB3's
``ortho_init=False``, ``layer_gain``). The MLPs' activation is SB3's ``activation_fn``
(``ACTIVATIONS``; tanh by default). Layers broadcast over leading axes.

How a network reads an observation is ``observation_input``: the MLP agents read it
flattened (SB3's FlattenExtractor); the CNN policy (SB3's NatureCNN) reads a float image of
its image channels scaled to [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.spaces import Box, Dict, Discrete, Space
from jaxplan.errors import ConfigError

Params = dict[str, Any]
SQRT2 = math.sqrt(2.0)
# SB3's policy_kwargs activation_fn: nn.Tanh (its default) or nn.ReLU (rl-zoo's tuned MuJoCo entries)
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {"tanh": jnp.tanh, "relu": jax.nn.relu}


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


def layer_gain(config: Any, gain: float) -> float | None:
    """``gain`` where ``config.ortho_init`` (SB3's orthogonal init), else None: PyTorch's
    default init for every layer, as SB3 skips its whole orthogonal pass on ``ortho_init=False``."""
    return gain if config.ortho_init else None


def mlp_init(key: jax.Array, n_in: int, sizes: Sequence[int], gain: float | None = SQRT2) -> list[Params]:
    keys = jax.random.split(key, max(len(sizes), 1))
    layers, d = [], n_in
    for k, n in zip(keys, sizes):
        layers.append(dense_init(k, d, n, gain))
        d = n
    return layers


def torso_init(key: jax.Array, n_in: int, config: Any) -> list[Params]:
    """One MLP branch of ``config.hidden`` widths (policy, value or transition), hidden gain
    sqrt(2) (``layer_gain``)."""
    return mlp_init(key, n_in, config.hidden, layer_gain(config, SQRT2))


def mlp(layers: Sequence[Params], x: jax.Array, activation: str = "tanh") -> jax.Array:
    """SB3's MlpExtractor branch: ``ACTIVATIONS[activation]`` after every layer (including the last)."""
    fn = ACTIVATIONS[activation]
    for p in layers:
        x = fn(dense(p, x))
    return x


# SB3's NatureCNN (Mnih et al. 2015): (out channels, kernel, stride) of its three convolutions
# (valid padding, torch's default), each followed by a ReLU, then Linear -> 512 and a ReLU.
NATURE_CNN: tuple[tuple[int, int, int], ...] = ((32, 8, 4), (64, 4, 2), (64, 3, 1))
NATURE_CNN_FEATURES = 512


def conv_init(key: jax.Array, kernel: int, c_in: int, c_out: int, gain: float = SQRT2) -> Params:
    """A ``kernel`` x ``kernel`` convolution, HWIO weights: orthogonal over the (kernel^2 c_in,
    c_out) fan-in matrix, as torch's ``orthogonal_`` on a Conv2d weight (SB3), zero bias."""
    w = orthogonal(key, kernel * kernel * c_in, c_out, gain).reshape(kernel, kernel, c_in, c_out)
    return {"w": w, "b": jnp.zeros((c_out,), jnp.float32)}


def conv(p: Params, x: jax.Array, stride: int) -> jax.Array:
    """y = x * W + b: valid cross-correlation of NHWC images ``x`` (torch's Conv2d)."""
    y = jax.lax.conv_general_dilated(x, p["w"], (stride, stride), "VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["b"]


def nature_cnn_init(key: jax.Array, image_shape: tuple[int, int, int]) -> Params:
    """NatureCNN for (H, W, C) images; orthogonal gain sqrt(2) throughout, as SB3's
    features extractor. An 80 x 60 frame leaves 6 x 4 x 64 = 1536 inputs to the dense layer."""
    H, W, c = image_shape
    keys = jax.random.split(key, len(NATURE_CNN) + 1)
    convs, h, w = [], H, W
    for k, (c_out, kernel, stride) in zip(keys, NATURE_CNN):
        h, w = (h - kernel) // stride + 1, (w - kernel) // stride + 1
        if h < 1 or w < 1:
            raise ConfigError(f"NatureCNN needs images of at least 36 x 36 pixels, got {H} x {W} (H x W)")
        convs.append(conv_init(k, kernel, c, c_out))
        c = c_out
    return {"convs": convs, "dense": dense_init(keys[-1], h * w * c, NATURE_CNN_FEATURES)}


def nature_cnn(p: Params, x: jax.Array) -> jax.Array:
    """(..., H, W, C) images in [0, 1] -> (..., 512) features."""
    lead = x.shape[:-3]
    y = x.reshape((-1,) + x.shape[-3:])
    for layer, (_, _, stride) in zip(p["convs"], NATURE_CNN):
        y = jax.nn.relu(conv(layer, y, stride))
    y = jax.nn.relu(dense(p["dense"], y.reshape(y.shape[0], -1)))
    return y.reshape(lead + (NATURE_CNN_FEATURES,))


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


def head_init(key: jax.Array, n_in: int, spec: ActionSpec, n_heads: int, gain: float | None = 0.01,
              log_std_init: float = 0.0) -> Params:
    """Action head for ``n_heads`` sub-policies: logits (or means) Linear(n_in -> heads * n);
    for a box, a state-independent log std per head and dimension, started at SB3's
    ``log_std_init``."""
    p = {"dense": dense_init(key, n_in, n_heads * spec.n, gain)}
    if not spec.discrete:
        p["log_std"] = jnp.full((n_heads, spec.n), log_std_init, jnp.float32)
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


# --- observations ---------------------------------------------------------------------------

ObsInput = tuple[Callable[[Any], jax.Array], int | tuple[int, int, int]]


def observation_input(space: Space, network: str) -> ObsInput:
    """How ``network`` reads one observation of ``space``: (preprocess, input size).

    "mlp": ``flatten_obs`` and the flat size (a Box observation). "cnn": the image
    channels (``image_channels``) and the image's (H, W, C). The core stores the
    preprocessed observations in its rollouts and hands the input size to ``init_params``.
    """
    if network == "cnn":
        return image_channels(space)
    if getattr(space, "shape", None) is None:
        raise ConfigError(f"the mlp network reads flat Box observations, not {space!r}; use network 'cnn'")
    return flatten_obs, int(np.prod(space.shape))


def _unit_scale(space: Box) -> Callable[[jax.Array], jax.Array]:
    """x -> (x - low) / (high - low) as float32 (x / 255 for uint8 RGB, SB3's image
    preprocessing), with a channel axis added to (H, W) images; unbounded boxes stay as they are."""
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    bounded = bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low))
    rank2 = len(space.shape) == 2

    def bounds(b: np.ndarray) -> Any:
        if b.ndim == 0:
            return float(b)
        b = np.broadcast_to(b, space.shape)
        return jnp.asarray(b[..., None] if rank2 else b)

    low_c, range_c = bounds(low), bounds(high - low)

    def scale(x: jax.Array) -> jax.Array:
        x = jnp.asarray(x, jnp.float32)
        x = x[..., None] if rank2 else x
        return (x - low_c) / range_c if bounded else x

    return scale


def image_channels(space: Space) -> ObsInput:
    """The CNN's input: one (H, W, C) float32 image of the image parts of ``space``, each
    scaled to [0, 1] by its bounds (``_unit_scale``). A Box of shape (H, W, C) or (H, W) is
    the image; in a Dict, the Boxes of those shapes are stacked along the channels in the
    Dict's order (Maze3D: RGB / 255, then depth / its bound, C = 4) and the other entries
    (Maze3D's pose) are not read: the CNN policy sees the RGB-D frame only.
    """
    is_image = lambda s: isinstance(s, Box) and len(s.shape) in (2, 3)  # noqa: E731
    if isinstance(space, Dict):
        parts = [(k, s) for k, s in space.spaces.items() if is_image(s)]
    elif is_image(space):
        parts = [(None, space)]
    else:
        parts = []
    if not parts:
        raise ConfigError(f"the cnn network needs image observations (Box (H, W[, C]) or a Dict of them), not {space!r}")
    sizes = {tuple(s.shape[:2]) for _, s in parts}
    if len(sizes) > 1:
        raise ConfigError(f"the cnn network stacks images of one size; {space!r} has sizes {sorted(sizes)}")
    (H, W), = sizes
    channels = sum(s.shape[2] if len(s.shape) == 3 else 1 for _, s in parts)
    scales = [(k, _unit_scale(s)) for k, s in parts]

    def preprocess(obs: Any) -> jax.Array:
        images = [scale(obs if k is None else obs[k]) for k, scale in scales]
        return images[0] if len(images) == 1 else jnp.concatenate(images, axis=-1)

    return preprocess, (H, W, channels)
