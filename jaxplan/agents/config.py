"""The typed, frozen training configuration and the thesis' settings
(docs/reference.md#option-agents).

Fields marked static (``pytree_node=False``) fix the program's structure: shapes, loop
lengths, which environment. The others are pytree leaves, so a sweep can ``jax.vmap``
over them (e.g. learning rates) inside one compiled program.
"""

from __future__ import annotations

from typing import Any

from flax import struct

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
        if self.network not in NETWORKS:
            raise ConfigError(f"unknown network {self.network!r}; allowed: {', '.join(NETWORKS)}")
        if self.algorithm not in NETWORKS[self.network]:
            raise ConfigError(f"network {self.network!r} is for {', '.join(NETWORKS[self.network])}, not {self.algorithm}")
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
    PPO defaults with observation normalisation ("normalize: true"): 1 env,
    n_steps 2048, batch 64 (PPO-LSTM: 64-step chunks of the rollout), 10 epochs, gamma 0.99,
    lambda 0.95, lr 3e-4, clip 0.2, 1e6 steps.
    (rl-zoo's VecNormalize also scales rewards; only observations are normalised here.)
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
        # PPO-LSTM's minibatches are 64-step chunks of the one env's rollout, each from its
        # stored memory (agents/core._minibatches), as sb3-contrib's recurrent buffer.
        base = dict(
            env=MUJOCO_TASKS[setting], env_kwargs=(), total_steps=1_000_000, n_envs=1, n_steps=2048,
            batch_size=64, n_epochs=10, gamma=0.99, gae_lambda=0.95, ent_coef=0.0,
            learning_rate=3e-4, clip_range=0.2, normalize_obs=True,
        )
    else:
        raise ConfigError(f"unknown setting {setting!r}; allowed: {', '.join(SETTINGS)}")
    base.update(ALGORITHM_DEFAULTS.get(algorithm, {}))
    base.update(overrides)
    try:
        return TrainConfig(algorithm=algorithm, **base).validate()
    except TypeError as e:
        raise ConfigError(f"bad training option: {e}") from None
