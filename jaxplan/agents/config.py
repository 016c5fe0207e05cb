"""The typed, frozen training configuration and the thesis' settings
(docs/reference.md#option-agents).

Fields marked static (``pytree_node=False``) fix the program's structure: shapes, loop
lengths, which environment. The others are pytree leaves, so a sweep can ``jax.vmap``
over them (e.g. learning rates) inside one compiled program.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from flax import struct

from jaxplan.agents.networks import ACTIVATIONS
from jaxplan.errors import ConfigError

ALGORITHMS: tuple[str, ...] = ("ppo", "ppoc", "soap", "ppoem", "ppo-lstm", "dac", "a2c")
# The Stable-Baselines3 defaults, in full, of the algorithms whose defaults are not
# TrainConfig's (SB3's PPO): A2C (stable_baselines3.A2C; Mnih et al. 2016, synchronous),
# whose RMSprop constants (alpha 0.99, eps 1e-5) are TrainConfig.rmsprop_*.
# ``algorithm_config`` and ``setting_config`` start from these.
ALGORITHM_DEFAULTS: dict[str, dict[str, Any]] = {
    "a2c": dict(n_steps=5, learning_rate=7e-4, gae_lambda=1.0, optimizer="rmsprop", anneal_lr=False,
                normalize_advantage=False, gamma=0.99, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5),
}
# "mlp": SB3's MlpPolicy on the flattened observation; "cnn": SB3's CnnPolicy, one NatureCNN
# shared by the policy and the value on the image channels (networks.observation_input).
NETWORKS: dict[str, tuple[str, ...]] = {"mlp": ALGORITHMS, "cnn": ("ppo", "a2c")}
OPTIMIZERS: tuple[str, ...] = ("adam", "rmsprop")
# Forms of an algorithm besides its "default" one: PPOC as the thesis authors' code trains
# it (jaxplan.agents.ppoc.PPOCAuthors).
ALGORITHM_VARIANTS: dict[str, tuple[str, ...]] = {"ppoc": ("default", "authors")}
CORRIDOR_STEPS: dict[int, int] = {3: 8_000, 10: 40_000, 20: 100_000}
# MuJoCo settings -> the registry name of the MJX task (envs/mjx, Gymnasium v5 definitions)
MUJOCO_TASKS: dict[str, str] = {
    "ant": "Ant-v5", "halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "humanoid": "Humanoid-v5",
    "reacher": "Reacher-v5", "swimmer": "Swimmer-v5", "walker2d": "Walker2d-v5",
}
# rl-zoo's tuned PPO entries for the MuJoCo tasks (DLR-RM/rl-baselines3-zoo,
# hyperparams/ppo.yml): what each sets beyond SB3's PPO defaults (TrainConfig's
# hyperparameters, with MUJOCO_DEFAULTS' rollout and minibatch). Every entry also has
# `normalize: true` (VecNormalize: observations and rewards), one env and, in the thesis,
# 1e6 steps (rl-zoo's Humanoid entry is for 1e7).
MUJOCO_DEFAULTS: dict[str, Any] = dict(n_envs=1, n_steps=2048, batch_size=64, total_steps=1_000_000,
                                       normalize_obs=True, normalize_reward=True)
# rl-zoo's policy_kwargs of three entries: dict(log_std_init=-2, ortho_init=False,
# activation_fn=nn.ReLU, net_arch=dict(pi=[256, 256], vf=[256, 256])).
_RELU_256: dict[str, Any] = dict(hidden=(256, 256), activation="relu", ortho_init=False, log_std_init=-2.0)
# The TrainConfig fields that are policy_kwargs (the network), not the algorithm's hyperparameters.
POLICY_OPTIONS: tuple[str, ...] = ("hidden", "activation", "ortho_init", "log_std_init")
MUJOCO_HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    "ant": {},
    "halfcheetah": dict(batch_size=64, n_steps=512, gamma=0.98, learning_rate=2.0633e-5, ent_coef=0.000401762,
                        clip_range=0.1, n_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096, **_RELU_256),
    "hopper": dict(batch_size=32, n_steps=512, gamma=0.999, learning_rate=9.80828e-5, ent_coef=0.00229519,
                   clip_range=0.2, n_epochs=5, gae_lambda=0.99, max_grad_norm=0.7, vf_coef=0.835671, **_RELU_256),
    "humanoid": dict(batch_size=256, n_steps=512, gamma=0.95, learning_rate=3.56987e-5, ent_coef=0.00238306,
                     clip_range=0.3, n_epochs=5, gae_lambda=0.9, max_grad_norm=2.0, vf_coef=0.431892, **_RELU_256),
    "reacher": dict(batch_size=32, n_steps=512, gamma=0.9, learning_rate=1.04019e-4, ent_coef=7.52585e-08,
                    clip_range=0.3, n_epochs=5, gae_lambda=1.0, max_grad_norm=0.9, vf_coef=0.950368),
    "swimmer": dict(gamma=0.9999),
    "walker2d": dict(batch_size=32, n_steps=512, gamma=0.99, learning_rate=5.05041e-5, ent_coef=0.000585045,
                     clip_range=0.1, n_epochs=20, gae_lambda=0.95, max_grad_norm=1.0, vf_coef=0.871923),
}
SETTINGS: tuple[str, ...] = tuple(f"corridor-{n}" for n in CORRIDOR_STEPS) + ("cartpole",) + tuple(MUJOCO_TASKS)


def check_variant(algorithm: str, variant: str) -> str:
    """``variant`` if ``algorithm`` has that form (``ALGORITHM_VARIANTS``), else ConfigError."""
    variants = ALGORITHM_VARIANTS.get(algorithm, ("default",))
    if variant not in variants:
        raise ConfigError(f"{algorithm} has no variant {variant!r}; allowed: {', '.join(variants)}")
    return variant


def _static(default: Any) -> Any:
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class TrainConfig:
    """One training run of one agent (SB3 semantics; the defaults are SB3's PPO's, and
    ``algorithm_config`` applies another algorithm's, ``ALGORITHM_DEFAULTS``)."""

    # --- structure (static) ---
    algorithm: str = _static("ppo")
    variant: str = _static("default")  # the algorithm's form (ALGORITHM_VARIANTS)
    env: str = _static("Corridor-v0")
    env_kwargs: tuple[tuple[str, Any], ...] = _static(())  # e.g. (("length", 3),)
    # The greedy evaluation's environment keywords (None: env_kwargs), e.g. unseen levels.
    eval_env_kwargs: Any = _static(None)
    total_steps: int = _static(8_000)  # rounded up to whole rollouts, as SB3 does
    n_envs: int = _static(1)
    n_steps: int = _static(64)  # rollout length per env
    batch_size: int = _static(256)  # minibatch size; >= n_envs * n_steps means full batch
    n_epochs: int = _static(10)
    n_options: int = _static(4)
    hidden: tuple[int, ...] = _static((64, 64))  # policy / value / transition MLPs
    activation: str = _static("tanh")  # those MLPs' activation (networks.ACTIVATIONS; SB3's activation_fn)
    ortho_init: bool = _static(True)  # SB3's orthogonal init; False: PyTorch's default init (networks.layer_gain)
    log_std_init: float = _static(0.0)  # Gaussian policies' initial log std (SB3's log_std_init)
    mixer_dim: int = _static(128)  # SOAP/PPOEM transition feature mixer width
    lstm_hidden: int = _static(64)
    anneal_lr: bool = _static(False)  # lr * progress_remaining (rl-zoo "lin_")
    anneal_clip: bool = _static(False)
    normalize_obs: bool = _static(False)  # running mean/std of observations (envs.normalize), pooled over envs
    normalize_reward: bool = _static(False)  # rewards / running std of the discounted return (SB3 VecNormalize)
    network: str = _static("mlp")  # NETWORKS: the policy's torso
    optimizer: str = _static("adam")  # OPTIMIZERS; SB3's A2C uses RMSprop (use_rms_prop)
    adam_eps: float = _static(1e-5)
    rmsprop_alpha: float = _static(0.99)  # SB3 A2C's torch RMSprop(alpha, eps)
    rmsprop_eps: float = _static(1e-5)
    normalize_advantage: bool = _static(False)  # A2C only (SB3's normalize_advantage); PPO agents always normalise
    return_window: int = _static(100)  # "return" = mean of the last 100 training episodes
    curve_points: int = _static(100)  # learning-curve points kept (downsampled updates)
    eval_envs: int = _static(32)  # greedy evaluation episodes
    eval_steps: int = _static(0)  # steps per evaluation episode; 0 = the env's max_steps
    # --- sweepable hyperparameters (pytree leaves) ---
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    option_ent_coef: float = 0.01  # PPOC, DAC: entropy bonus of the option choice
    termination_reg: float = 0.01  # PPOC: margin added to the termination advantage

    @property
    def rollout_size(self) -> int:
        return self.n_envs * self.n_steps

    @property
    def n_updates(self) -> int:
        return -(-self.total_steps // self.rollout_size)

    def validate(self) -> "TrainConfig":
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"unknown algorithm {self.algorithm!r}; allowed: {', '.join(ALGORITHMS)}")
        check_variant(self.algorithm, self.variant)
        for name in ("total_steps", "n_envs", "n_steps", "batch_size", "n_epochs", "n_options"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"unknown activation {self.activation!r}; allowed: {', '.join(ACTIVATIONS)}")
        if self.network not in NETWORKS:
            raise ConfigError(f"unknown network {self.network!r}; allowed: {', '.join(NETWORKS)}")
        if self.algorithm not in NETWORKS[self.network]:
            raise ConfigError(f"network {self.network!r} is for {', '.join(NETWORKS[self.network])}, not {self.algorithm}")
        if self.algorithm == "ppo-lstm" or self.network == "cnn":
            own = ("ppo-lstm's network is its own (ReLU layers, PyTorch init)" if self.algorithm == "ppo-lstm"
                   else "the cnn network is NatureCNN (ReLU, orthogonal init)")
            defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
            for name in ("activation", "ortho_init"):
                if getattr(self, name) != defaults[name]:
                    raise ConfigError(f"{name} is an option of the mlp agents' networks; {own}")
        if self.network == "cnn" and self.normalize_obs:
            raise ConfigError("normalize_obs is for flat observations; the cnn network scales its image channels to [0, 1]")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"unknown optimizer {self.optimizer!r}; allowed: {', '.join(OPTIMIZERS)}")
        mb = min(self.batch_size, self.rollout_size)
        if self.algorithm != "a2c" and self.rollout_size % mb:  # A2C steps once on the whole rollout
            raise ConfigError(
                f"batch_size {self.batch_size} must divide n_envs * n_steps = {self.rollout_size}"
            )
        n_mb = self.rollout_size // mb
        if self.algorithm == "ppo-lstm" and not (
                mb % self.n_steps == 0 or (self.n_envs < n_mb and n_mb % self.n_envs == 0 and self.n_steps % (n_mb // self.n_envs) == 0)):
            raise ConfigError(
                f"ppo-lstm trains on sequences: batch_size {self.batch_size} must be a multiple of n_steps "
                f"{self.n_steps} (whole rollouts), or cut each env's rollout into equal chunks (one per minibatch)"
            )
        return self


def algorithm_config(algorithm: str, **overrides: Any) -> TrainConfig:
    """``TrainConfig`` for ``algorithm`` with its SB3 defaults (``ALGORITHM_DEFAULTS``; PPO's
    for the others) and ``overrides``, validated; e.g. ``algorithm_config("a2c", env="CartPole-v1")``."""
    try:
        return TrainConfig(algorithm=algorithm, **{**ALGORITHM_DEFAULTS.get(algorithm, {}), **overrides}).validate()
    except TypeError as e:
        raise ConfigError(f"bad training option: {e}") from None


def setting_config(algorithm: str, setting: str, **overrides: Any) -> TrainConfig:
    """The thesis' hyperparameters for ``setting`` (docs/reference.md#option-agents), with
    ``overrides``.

    corridor-L: 1 env, n_steps 64, batch 256, 10 epochs, gamma 0.99, lambda 1, ent 0,
    clip 0.2, lr 3e-4, 8k / 40k / 100k steps for L = 3 / 10 / 20.
    cartpole: rl-zoo's tuned CartPole-v1: 8 envs, 1e5 steps, n_steps 32, batch 256,
    lambda 0.8, gamma 0.98, 20 epochs, lr 1e-3 and clip 0.2 both decayed linearly; PPO-LSTM
    with sb3-contrib's tuned entry (the authors' ``ppo_lstm.yml``): the same plus
    ``normalize: true``, i.e. VecNormalize's observation normalisation and reward scaling.
    MuJoCo tasks (ant, halfcheetah, hopper, humanoid, reacher, swimmer, walker2d): rl-zoo's
    tuned PPO entry of each task (``MUJOCO_HYPERPARAMETERS`` over SB3's PPO defaults,
    ``MUJOCO_DEFAULTS``), observation normalisation and reward scaling ("normalize: true"),
    1 env, 1e6 steps, for every agent (the thesis trains all of them with these entries).
    PPO-LSTM takes the entry's hyperparameters but keeps its own network (the thesis'
    policy_kwargs for it, ``jaxplan.agents.ppo_lstm``), so not the entry's
    ``POLICY_OPTIONS``; its minibatches are batch_size-step chunks of the rollout.
    A2C (a MiniWorld baseline, not one of the thesis' SOAP-chapter agents): the setting's
    environment, envs, budget and normalisation with SB3's A2C hyperparameters
    (``ALGORITHM_DEFAULTS``) instead of the PPO ones (rl-zoo's A2C CartPole-v1 entry is
    the same: 8 envs and SB3's defaults).
    """
    if setting.startswith("corridor-"):
        try:
            length = int(setting.split("-", 1)[1])
        except ValueError:
            raise ConfigError(f"unknown setting {setting!r}; allowed: {', '.join(SETTINGS)}") from None
        base: dict[str, Any] = dict(
            env="Corridor-v0", env_kwargs=(("length", length),),
            total_steps=CORRIDOR_STEPS.get(length, 5_000 * length), n_envs=1, n_steps=64,
            batch_size=256, n_epochs=10, gamma=0.99, gae_lambda=1.0, ent_coef=0.0,
            clip_range=0.2, learning_rate=3e-4,
        )
    elif setting == "cartpole":
        base = dict(
            env="CartPole-v1", env_kwargs=(), total_steps=100_000, n_envs=8, n_steps=32,
            batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8, ent_coef=0.0,
            learning_rate=1e-3, clip_range=0.2, anneal_lr=True, anneal_clip=True,
            normalize_obs=algorithm == "ppo-lstm", normalize_reward=algorithm == "ppo-lstm",
        )
    elif setting in MUJOCO_TASKS:
        # PPO-LSTM's minibatches are batch_size-step chunks of the one env's rollout, each from
        # its stored memory (agents/core._minibatches), as sb3-contrib's recurrent buffer.
        entry = MUJOCO_HYPERPARAMETERS[setting]
        if algorithm == "ppo-lstm":
            entry = {k: v for k, v in entry.items() if k not in POLICY_OPTIONS}
        base = dict(env=MUJOCO_TASKS[setting], env_kwargs=(), **{**MUJOCO_DEFAULTS, **entry})
    else:
        raise ConfigError(f"unknown setting {setting!r}; allowed: {', '.join(SETTINGS)}")
    base.update(ALGORITHM_DEFAULTS.get(algorithm, {}))
    base.update(overrides)
    try:
        return TrainConfig(algorithm=algorithm, **base).validate()
    except TypeError as e:
        raise ConfigError(f"bad training option: {e}") from None
