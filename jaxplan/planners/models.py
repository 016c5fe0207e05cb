"""Differentiable planners on grids: VIN, GPPN and CALVIN, in 2D and embodied forms.

Every model maps a batch of observation maps ``(B, H, W, C)`` (channels last, as
``envs.navigation`` returns them) to a :class:`Plan`: action scores at every state, shape
``(B, A, H, W)`` in 2D or ``(B, A, O, H, W)`` embodied (``O = 8`` orientations, states
``(o, row, col)``), read out at the agent's pose and trained with a cross-entropy against the
expert action. Hyper-parameters follow the reference implementations
(docs/reference.md#planners) and the thesis (chapter:calvin).

Iteration count convention (docs/reference.md#planners): ``iterations = K`` means K
backups after the initial evaluation (Q_0 from the reward alone), i.e. K + 1 evaluations of
Q, as in the CALVIN reference code, for all three planners.
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from envs import grid
from jaxplan.kernels import grid_value_iteration_batched


@struct.dataclass
class Plan:
    """What a planner computes for a batch of maps.

    scores: (B, A, H, W) / (B, A, O, H, W), the action scores the policy acts on (Q for
      CALVIN, the policy layer's logits for VIN and GPPN).
    value: (B, H, W) / (B, O, H, W), the value map after the last iteration (VIN, CALVIN;
      zeros for GPPN, which has none); the warm start of the next rollout step.
    reward: (B, H, W) / (B, O, H, W), a reward map for figures (VIN: the predicted reward,
      broadcast over orientations; CALVIN: max_a R(s, a); GPPN: zeros).
    availability_logits: CALVIN only, (B, A, H, W) / (B, A, O, H, W), the logits of A
      before the threshold (trained by L_A); None otherwise.
    motion_logits: CALVIN only, the logits of the motion kernel flattened over the offsets
      it is a distribution over: (A, kh*kw) in 2D, (A, O, O*kh*kw) embodied; None otherwise.
    """

    scores: jax.Array
    value: jax.Array
    reward: jax.Array
    availability_logits: Optional[jax.Array] = None
    motion_logits: Optional[jax.Array] = None


def conv2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """'SAME' (zero padded) cross-correlation, x (B, H, W, C), kernel (kh, kw, C, F):
    y[b, r, c] = sum_{i, j} x[b, r + i - kh//2, c + j - kw//2] @ kernel[i, j].

    Kernels larger than 3x3 with one output channel (GPPN's 9x9 and 5x5 input maps)
    contract the channels first, then add shifted slices (``_shifted_sum``, which has its
    own gradient): GPPN's forward plus backward pass is faster this way than with
    ``lax.conv_general_dilated`` (9x9) or with shifted slices times matrices (5x5). Other
    kernels are ``patch_conv2d``'s one matrix product.
    """
    kh, kw, C, F = kernel.shape
    if kh * kw > 9 and F == 1:
        z = jnp.einsum("bhwc,dc->dbhw", x, kernel.reshape(kh * kw, C))
        return _shifted_sum(z, kh, kw)[..., None]
    return patch_conv2d(x, kernel)


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _shifted_sum(z: jax.Array, kh: int, kw: int) -> jax.Array:
    """y[b, r, c] = sum_{i, j} z[i kw + j, b, r + i - kh//2, c + j - kw//2] (zero outside the
    map), z (kh kw, B, H, W). Its transpose, the gradient below, is the stack of dy shifted the
    other way. XLA's own transpose (a pad per offset, then their sum) makes GPPN's whole
    gradient far slower with 9x9 kernels."""
    _, _, H, W = z.shape
    ph, pw = kh // 2, kw // 2
    zp = jnp.pad(z, ((0, 0), (0, 0), (ph, ph), (pw, pw)))
    out = None
    for i in range(kh):
        for j in range(kw):
            term = zp[i * kw + j, :, i : i + H, j : j + W]
            out = term if out is None else out + term
    return out


def _shifted_sum_fwd(z: jax.Array, kh: int, kw: int):
    return _shifted_sum(z, kh, kw), None


def _shifted_sum_bwd(kh: int, kw: int, _, dy: jax.Array):
    """dz[i kw + j, b, s] = dy[b, s - (i - kh//2, j - kw//2)] (zero where that is off the map)."""
    _, H, W = dy.shape
    ph, pw = kh // 2, kw // 2
    dyp = jnp.pad(dy, ((0, 0), (ph, ph), (pw, pw)))
    return (jnp.stack([dyp[:, 2 * ph - i : 2 * ph - i + H, 2 * pw - j : 2 * pw - j + W]
                       for i in range(kh) for j in range(kw)]),)


_shifted_sum.defvjp(_shifted_sum_fwd, _shifted_sum_bwd)


def patch_conv2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """The 'SAME' (zero padded) cross-correlation of ``conv2d`` as one matrix product:
    y[b, r, c] = patches[b, r, c] @ kernel.reshape(kh kw C, F), with patches[b, r, c] the
    kh x kw window of x around (r, c) flattened in (i, j, channel) order. For the planners'
    input layers (few input channels, 15x15 maps, e.g. CALVIN's availability net: 3x3 conv
    3 -> 64 then 1x1 conv 64 -> 10) XLA on CPU runs the forward plus backward pass of this
    faster than ``lax.conv_general_dilated``, whose weight gradient is slow at these sizes."""
    kh, kw, C, F = kernel.shape
    _, H, W, _ = x.shape
    if kh * kw == 1:
        return x @ kernel.reshape(C, F)
    xp = jnp.pad(x, ((0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)))
    patches = jnp.concatenate([xp[:, i : i + H, j : j + W, :] for i in range(kh) for j in range(kw)], axis=-1)
    return patches @ kernel.reshape(kh * kw * C, F)


class Conv(nn.Module):
    """``flax.linen.Conv(features, kernel_size, padding="SAME")`` with the same parameters
    (names ``kernel`` (kh, kw, C, F) and ``bias`` (F,), the same initialisers, so the same
    values from the same key), computed by ``patch_conv2d``."""

    features: int
    kernel_size: tuple[int, int]
    torch_init: bool = False  # PyTorch's Conv2d initialisers instead (``torch_uniform``)
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        shape = (kh, kw, x.shape[-1], self.features)
        fan_in = kh * kw * x.shape[-1]
        kernel_init = torch_uniform(fan_in) if self.torch_init else nn.initializers.lecun_normal()
        kernel = self.param("kernel", kernel_init, shape)
        y = patch_conv2d(x, kernel)
        if not self.use_bias:
            return y
        bias_init = torch_uniform(fan_in) if self.torch_init else nn.initializers.zeros_init()
        return y + self.param("bias", bias_init, (self.features,))


def torch_uniform(fan_in: int):
    """PyTorch's default initialiser for ``nn.Conv2d`` and ``nn.Linear`` weights and biases,
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kaiming_uniform with a = sqrt(5)), fan_in = input
    channels x kernel area: what the reference implementations' layers start from."""
    bound = 1.0 / float(fan_in) ** 0.5

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def conv2d_batch_last(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """The zero-padded cross-correlation of ``conv2d`` in the batch-last layout:
    x (C, H, W, B), kernel (kh, kw, C, F) -> (F, H, W, B)."""
    kh, kw, C, F = kernel.shape
    _, H, W, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)))
    out = None
    for i in range(kh):
        for j in range(kw):
            window = xp[:, i : i + H, j : j + W, :]
            if C == 1:
                term = kernel[i, j, 0][:, None, None, None] * window
            else:
                term = jnp.einsum("cf,chwb->fhwb", kernel[i, j], window)
            out = term if out is None else out + term
    return out


def _initial_value(default: jax.Array, v0: Optional[jax.Array], warm: Optional[jax.Array]) -> jax.Array:
    """V_0: ``default`` (cold start), or ``v0`` where ``warm`` (per sample) is true."""
    if v0 is None:
        return default
    if warm is None:
        return v0.astype(default.dtype)
    w = jnp.reshape(jnp.asarray(warm, bool), (-1,) + (1,) * (default.ndim - 1))
    return jnp.where(w, v0.astype(default.dtype), default)


class Planner(nn.Module):
    """What every planner is called with: ``planner(maps, v0=None, warm=None,
    iterations=None) -> Plan`` for maps (B, H, W, C); ``v0`` (the ``value`` of an earlier
    plan) warm-starts the samples where ``warm`` (B,) is true (all if ``warm`` is None; a
    planner without a value map ignores it); ``iterations`` overrides the ``iterations``
    field. Each planner defines ``plan(maps, v0, warm, K)``."""

    def __call__(
        self,
        maps: jax.Array,
        v0: Optional[jax.Array] = None,
        warm: Optional[jax.Array] = None,
        iterations: Optional[int] = None,
    ) -> Plan:
        return self.plan(maps, v0, warm, self.iterations if iterations is None else iterations)


class CALVIN(Planner):
    """CALVIN (thesis, sec:calvin/method).

    Availability: Conv3x3(C -> hidden) -> ReLU -> Conv1x1(hidden -> (A + 1) * O'), O' = 1 in
    2D, 8 embodied; A(s, a) = sigmoid(logit_a(s) - logit_threshold(s)).
    Motion: P = softmax(10 W) over the kh x kw offsets (2D, W of shape (A, kh, kw)) or jointly
    over (o', offset) for each (a, o) (embodied, W of shape (A, O, O, kh, kw)); W ~ N(0, s^2)
    with s = ``motion_init_std`` (the authors' code: s = 1, a nearly one-hot random P; s = 0
    starts P uniform, so L_P starts at log(number of offsets) rather than the tens of nats
    of the one-hot start that the 200 classes of the embodied 5 x 5 kernel give).
    Reward (thesis, eq:calvin/method/reward_function):
    R(s, a) = A * sum_d P(d | a) r(a, d) - (1 - A) softplus(r_fail).
    Backup (thesis, eq:calvin/method/proposed_update):
    Q = R + gamma * A * N, N = P (*) V (zero padding), N_done = 0,
    V = max_a Q, computed by the shared kernel ``jaxplan.kernels.grid_value_iteration_batched``
    (its batch-last entry point; Q_0 = R, V_0 = max_a R or a warm start, then K backups).
    """

    num_actions: int
    terminal_action: int
    iterations: int
    num_orientations: int = 1  # 1: 2D (states = cells); 8: embodied (o, row, col)
    hidden: int = 150
    gamma: float = 0.99
    motion_size: int = 3
    motion_temperature: float = 10.0
    motion_init_std: float = 1.0

    @property
    def embodied(self) -> bool:
        return self.num_orientations > 1

    def motion(self) -> tuple[jax.Array, jax.Array]:
        """(motion logits, P) with the shapes of the class docstring (logits flattened)."""
        A, O, k = self.num_actions, self.num_orientations, self.motion_size
        if self.embodied:
            w = self.param("motion_weights", nn.initializers.normal(self.motion_init_std), (A, O, O, k, k))
            logits = self.motion_temperature * w.reshape(A, O, O * k * k)
            P = jax.nn.softmax(logits, axis=-1).reshape(A, O, O, k, k)
        else:
            w = self.param("motion_weights", nn.initializers.normal(self.motion_init_std), (A, k, k))
            logits = self.motion_temperature * w.reshape(A, k * k)
            P = jax.nn.softmax(logits, axis=-1).reshape(A, k, k)
        return logits, P

    @nn.compact
    def plan(self, maps: jax.Array, v0: Optional[jax.Array], warm: Optional[jax.Array], K: int) -> Plan:
        A, O = self.num_actions, self.num_orientations
        B, H, W, _ = maps.shape
        h = nn.relu(Conv(self.hidden, (3, 3), name="availability_hidden")(maps))
        out = Conv((A + 1) * O, (1, 1), name="availability_logits")(h)  # (B, H, W, (A+1)*O)
        # The value iteration runs batch-last, (A, O, H, W, B): the kernel's fast layout.
        out = out.reshape(B, H, W, A + 1, O).transpose(3, 4, 1, 2, 0)  # (A+1, O, H, W, B)
        avail_logits = out[:A]
        available = jax.nn.sigmoid(avail_logits - out[A:])
        motion_logits, P = self.motion()
        r = self.param("motion_reward", nn.initializers.zeros, P.shape)
        r_fail = self.param("fail_reward", nn.initializers.zeros, ())
        if not self.embodied:
            avail_logits, available = avail_logits[:, 0], available[:, 0]  # (A, H, W, B)
            expected = (P * r).sum(axis=(-2, -1))[:, None, None, None]  # (A, 1, 1, 1)
        else:
            expected = (P * r).sum(axis=(-3, -2, -1))[:, :, None, None, None]  # (A, O, 1, 1, 1)
        R = available * expected - (1.0 - available) * jax.nn.softplus(r_fail)
        batch_first = lambda x: jnp.moveaxis(x, -1, 0)
        batch_last = lambda x: jnp.moveaxis(x, 0, -1)
        V_init = _initial_value(batch_first(R.max(axis=0)), v0, warm)
        V, Q = grid_value_iteration_batched(P, available, R, self.gamma, iterations=K,
                                            terminal_action=self.terminal_action, v0=batch_last(V_init))
        return Plan(scores=batch_first(Q), value=batch_first(V), reward=batch_first(R.max(axis=0)),
                    availability_logits=batch_first(avail_logits), motion_logits=motion_logits)


class VIN(Planner):
    """Value Iteration Network (Tamar et al. 2016; thesis, eq:calvin/background/vin).

    Reward: Conv3x3(C -> hidden) -> Conv1x1(hidden -> 1) (no ReLU, as in the CALVIN
    repository's VIN). Q = conv_r(R) + gamma * conv_v(V) with Conv3x3 filters to l_q = 40
    channels, V = max over the l_q channels; Q_0 = conv_r(R), then K iterations; a 1x1
    policy layer l_q -> A gives the action scores at every state. The backup runs in
    ``jaxplan.kernels.grid_value_iteration_batched`` (the l_q channels as its actions).
    Embodied: V has one channel per orientation and Q has l_q x O channels (a 3D
    convolution of kernel (O, 3, 3) over the full orientation axis is a 2D convolution with
    O input channels); V(o) = max over the l_q channels of orientation o; the policy layer
    l_q -> A is shared over orientations. ``kernel_size`` (3; 5 on the 3D mazes' lattice,
    where a move spans up to 2 cells: thesis, sec:calvin/baselines) is that of conv_r and
    conv_v.

    Layers and initialisers are the CALVIN repository's (PyTorch defaults, ``torch_uniform``):
    conv_r and conv_v with biases, the reward's 1x1 and the policy layer without. The scale
    matters: with flax's lecun_normal (3 times the variance) the iteration's gain at
    initialisation is about 2.2 a backup, so V reaches about 1e13 after K = 40 (a median of
    about 6 with PyTorch's) and overflows to inf at K = 100 for some keys.
    """

    num_actions: int
    iterations: int
    num_orientations: int = 1
    hidden: int = 150
    q_channels: int = 40
    gamma: float = 0.99
    kernel_size: int = 3

    @nn.compact
    def plan(self, maps: jax.Array, v0: Optional[jax.Array], warm: Optional[jax.Array], K: int) -> Plan:
        A, O, L, k = self.num_actions, self.num_orientations, self.q_channels, self.kernel_size
        B, H, W, _ = maps.shape
        h = Conv(self.hidden, (3, 3), torch_init=True, name="reward_hidden")(maps)
        reward = Conv(1, (1, 1), torch_init=True, use_bias=False, name="reward")(h)  # (B, H, W, 1)
        w_r = self.param("q_reward_kernel", torch_uniform(k * k), (k, k, 1, L * O))
        b_r = self.param("q_reward_bias", torch_uniform(k * k), (L * O,))
        w_v = self.param("q_value_kernel", torch_uniform(k * k * O), (k, k, O, L * O))
        b_v = self.param("q_value_bias", torch_uniform(k * k * O), (L * O,))
        # The iterations run batch-last: V (O, H, W, B), Q (O, L, H, W, B) (fast on CPU).
        to_q = lambda x: x.reshape((O, L) + x.shape[1:])  # channel index o * L + l
        q_reward = to_q(conv2d_batch_last(reward.transpose(3, 1, 2, 0), w_r) + b_r[:, None, None, None])
        default = q_reward.max(axis=1)  # (O, H, W, B): V_0 = max_l conv_r(R)
        if K > 0:  # every backup adds gamma * conv_v(V) with its bias: R_l = conv_r(R)_l + gamma b_v[l]
            q_reward = q_reward + self.gamma * to_q(b_v[:, None, None, None])
        if v0 is not None:
            v0 = v0.reshape(B, O, H, W).transpose(1, 2, 3, 0).astype(default.dtype)
            V = v0 if warm is None else jnp.where(jnp.asarray(warm, bool), v0, default)
        else:
            V = default
        # The backup is CALVIN's with the l_q channels as actions, motion kernels w_v (not
        # normalised), availability 1 and no terminal action: Q_l = R_l + gamma sum_d
        # w_v[d, l] V(s + d), V = max_l Q_l. The shared kernel runs it (and its hand-written
        # reverse pass); embodied, kernel [l, o, o', i, j] = w_v[i, j, o', o L + l].
        if O == 1:
            motion, R, V = w_v[:, :, 0, :].transpose(2, 0, 1), q_reward[0], V[0]
        else:
            motion = w_v.reshape(k, k, O, O, L).transpose(4, 3, 2, 0, 1)
            R = q_reward.transpose(1, 0, 2, 3, 4)  # (L, O, H, W, B)
        _, q = grid_value_iteration_batched(motion, jnp.ones_like(R), R, self.gamma, iterations=K,
                                            terminal_action=None, v0=V)
        q = q[None] if O == 1 else q.transpose(1, 0, 2, 3, 4)  # (O, L, H, W, B)
        value = q.max(axis=1).transpose(3, 0, 1, 2)  # (B, O, H, W)
        scores = nn.Dense(A, use_bias=False, kernel_init=torch_uniform(L), name="policy")(
            q.transpose(4, 2, 3, 0, 1))  # (B, H, W, O, A)
        scores = scores.transpose(0, 4, 3, 1, 2)  # (B, A, O, H, W)
        reward_map = jnp.broadcast_to(reward[..., 0][:, None], (B, O, H, W))
        if O == 1:
            scores, value, reward_map = scores[:, :, 0], value[:, 0], reward_map[:, 0]
        return Plan(scores=scores, value=value, reward=reward_map)


class GPPN(Planner):
    """Gated Path Planning Network (Lee et al. 2018; docs/reference.md#planners).

    h = Conv3x3(C -> hidden); h_0, c_0 = two separate Conv3x3(hidden -> hidden) of h. Then
    K - 1 steps of x = ConvFxF(h -> 1), (h, c) = LSTMCell(x, (h, c)) with one LSTM cell of
    ``hidden`` units shared by every grid cell. Scores: Conv1x1(hidden -> A * O). No value,
    no max: the plan cannot be warm-started (``v0`` is ignored).
    """

    num_actions: int
    iterations: int = 20
    num_orientations: int = 1
    hidden: int = 150
    kernel_size: int = 9

    @nn.compact
    def plan(self, maps: jax.Array, v0: Optional[jax.Array], warm: Optional[jax.Array], K: int) -> Plan:
        del v0, warm
        A, O, D, F = self.num_actions, self.num_orientations, self.hidden, self.kernel_size
        B, H, W, _ = maps.shape
        x = Conv(D, (3, 3), name="embed")(maps)
        h = Conv(D, (3, 3), name="h0")(x).reshape(B * H * W, D)
        c = Conv(D, (3, 3), name="c0")(x).reshape(B * H * W, D)
        lecun = nn.initializers.lecun_normal()
        w_in = self.param("input_kernel", lecun, (F, F, D, 1))
        b_in = self.param("input_bias", nn.initializers.zeros, (1,))
        w_x = self.param("lstm_input", lecun, (1, 4 * D))
        w_h = self.param("lstm_hidden", nn.initializers.orthogonal(), (D, 4 * D))
        b = self.param("lstm_bias", nn.initializers.zeros, (4 * D,))
        # Input and hidden weights as one (1 + D, 4D) matrix: each step's gates are one matrix
        # product with the grid cells of the whole batch as rows. XLA on CPU runs the forward
        # pass of two products (the first of inner size 1) several times slower.
        w_gates = jnp.concatenate([w_x, w_h], axis=0)

        def lstm_step(carry, _):
            """x = conv(h); gates i, f, g, o = [x, h] W + b; c' = f c + i g; h' = o tanh(c')."""
            h, c = carry
            xin = conv2d(h.reshape(B, H, W, D), w_in).reshape(B * H * W, 1) + b_in
            gates = jnp.concatenate([xin, h], axis=-1) @ w_gates + b
            i, f, g, o = jnp.split(gates, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), None

        (h, c), _ = jax.lax.scan(lstm_step, (h, c), None, length=max(K - 1, 0))
        scores = Conv(A * O, (1, 1), name="policy")(h.reshape(B, H, W, D))
        scores = scores.reshape(B, H, W, A, O).transpose(0, 3, 4, 1, 2)  # (B, A, O, H, W)
        zeros = jnp.zeros((B, O, H, W), scores.dtype)
        if O == 1:
            scores, zeros = scores[:, :, 0], zeros[:, 0]
        return Plan(scores=scores, value=zeros, reward=zeros)


ALGORITHMS = ("vin", "gppn", "calvin")


def make_model(
    algorithm: str,
    embodied: bool,
    iterations: int,
    hidden: int = 150,
    vin_q_channels: int = 40,
    gppn_kernel: int = 9,
    gamma: float = 0.99,
    motion_size: int = 3,
    motion_init_std: float = 1.0,
) -> Planner:
    """The planner ``algorithm`` for 2D (9 actions, done = 8) or embodied (5 actions, done = 4);
    ``motion_size``: the side of CALVIN's motion kernel and of VIN's transition filters;
    ``motion_init_std``: CALVIN's motion-weight initialisation (``CALVIN``)."""
    A = grid.NUM_EMBODIED_ACTIONS if embodied else grid.NUM_ACTIONS
    O = grid.NUM_ORIENTATIONS if embodied else 1
    if algorithm == "calvin":
        done = grid.EMBODIED_DONE if embodied else grid.DONE
        return CALVIN(num_actions=A, terminal_action=done, iterations=iterations, num_orientations=O, hidden=hidden,
                      gamma=gamma, motion_size=motion_size, motion_init_std=motion_init_std)
    if algorithm == "vin":
        return VIN(num_actions=A, iterations=iterations, num_orientations=O, hidden=hidden, q_channels=vin_q_channels,
                   gamma=gamma, kernel_size=motion_size)
    if algorithm == "gppn":
        return GPPN(num_actions=A, iterations=iterations, num_orientations=O, hidden=hidden, kernel_size=gppn_kernel)
    raise ValueError(f"unknown planner {algorithm!r}; allowed: {', '.join(ALGORITHMS)}")


def scores_at(scores: jax.Array, pose: jax.Array) -> jax.Array:
    """Action scores (A,) at one pose: scores (A, H, W) with pose (r, c), or (A, O, H, W)
    with pose (o, r, c)."""
    if scores.ndim == 3:
        return scores[:, pose[0], pose[1]]
    return scores[:, pose[0], pose[1], pose[2]]
