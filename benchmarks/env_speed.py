"""env-speed: environment steps per second, vmapped over a batch, auto-reset on.

One configuration = (policy, environment, batch size). The measured program resets
``batch`` environments and runs ``steps`` vmapped steps of a uniformly random policy (its
actions and the steps' keys drawn ``DRAW_BLOCK`` steps at a time) in a ``lax.scan``
through the AutoReset and EpisodeStatistics wrappers (the code path a
training run uses); the program returns a checksum of every observation, so none of the
step's work is dropped by XLA's dead-code elimination. Compile time is measured apart; run time is the median of
``repeats`` executions. steps_per_second = batch * steps / run seconds.

Beside it, in the same configuration, the same program without the checksum:
``steps_per_second_obs_dropped``. XLA then deletes the observation's construction, so this
is the step as gymnax's and Jumanji's speed figures time it (their random-policy loops
never read the observation). The gap between the two is what building
and reading the observation costs; a policy reads it, so ``steps_per_second`` is the figure
to plan a training run by.

MuJoCo settings (envs/mjx with Gymnasium's v5 definitions: ``mjx-<task>`` with MJX physics,
``c-<task>`` with C MuJoCo called from the program) are measured the same way, and beside
them, in the same configuration, Gymnasium's own C-MuJoCo version of the task
(``gymnasium.make("<Task>-v5")``, one environment, float64) stepped in a plain Python loop
of random actions, resetting at episode ends, for ``gym_steps`` steps:
``gymnasium_steps_per_second`` and ``ratio_to_gymnasium`` (ours / Gymnasium). Only our
environment runs in the jitted program; Gymnasium's loop is timed after it on the same
machine. With the native C-MuJoCo step built, the ``c-`` settings' rollout is also timed
traced with the Python-callback step (``JAXPLAN_NATIVE=0``), its baseline in the same
process: ``steps_per_second_callback`` and ``ratio_to_callback`` (FFI step / callback).

The 3D maze settings (``maze3d-<rooms>``: ``Maze3D-v0``, one RGB-D frame a step) are
measured beside MiniWorld's own maze in the same way, when MiniWorld is installed
(``pip install -r benchmarks/requirements-miniworld.txt``; it renders with OpenGL, here
headless through pyglet's EGL): ``MiniWorld-MazeS3Fast-v0`` (MiniWorld's 0.7 m and 45
degree steps, as Maze3D-v0's) with the same rooms and image size, one environment in a
Python loop of random actions for ``miniworld_steps`` steps, each step's RGB observation
and its depth render (``render_depth``) making one RGB-D frame:
``miniworld_frames_per_second`` and ``ratio_to_miniworld`` (ours / MiniWorld). Where
MiniWorld cannot run, the record's note says why. On CPU, with the native kernels built,
the same rollout is also timed traced with the XLA renderer (``JAXPLAN_NATIVE=0``), the
baseline of the native one in the same process: ``steps_per_second_xla_renderer`` and
``ratio_to_xla_renderer`` (native / XLA).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp

from envs.spaces import Discrete
from jaxplan.errors import ConfigError
from jaxplan.kernels import _native
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext

ALGORITHMS = ("random",)
# setting -> (registry name, keyword arguments)
ENVIRONMENTS: dict[str, tuple[str, dict[str, Any]]] = {
    "maze-fully-observable": ("Maze-v0", {}),
    "maze-partially-observable": ("MazePartial-v0", {}),
    "maze-embodied": ("MazeEmbodied-v0", {}),
    "corridor-10": ("Corridor-v0", {"length": 10}),
    "cartpole": ("CartPole-v1", {}),
    # First-person 3D mazes: one step renders one 80 x 60 RGB-D frame, so steps/s is frames/s.
    "maze3d-3": ("Maze3D-v0", {"size": 3}),
    "maze3d-8": ("Maze3D-v0", {"size": 8}),
}
MJX_TASKS = ("Ant", "HalfCheetah", "Hopper", "Humanoid", "Reacher", "Swimmer", "Walker2d")
# The MuJoCo tasks under each physics backend (envs/mjx: "mjx-<task>" MJX, "c-<task>" C MuJoCo).
MUJOCO_BACKENDS = ("mjx", "c")
ENVIRONMENTS.update({f"{b}-{t.lower()}": (f"{t}-v5", {"backend": b}) for b in MUJOCO_BACKENDS for t in MJX_TASKS})
SETTINGS = tuple(ENVIRONMENTS)
BATCHES = (1, 16, 64, 128, 256, 1024, 4096, 16384)
VARIANTS = tuple(f"batch-{b}" for b in BATCHES)


def batch_size(variant: str) -> int:
    return int(variant.removeprefix("batch-"))


def observation_checksum(obs: Any) -> jax.Array:
    """A sum over every observation leaf: the program returns it, so XLA must build the
    observations, as a policy reading them would (a rollout that drops them times a step
    without its observation, which for the maze is the larger part of the step)."""
    return sum(jnp.sum(jnp.asarray(x, jnp.float32)) for x in jax.tree.leaves(obs))


# The random policy's actions and the steps' keys are drawn this many steps at a time, in
# one call each, not per step: on CPU JAX lowers threefry as a rolled loop of five
# iterations, and at large batches its per-step calls (a randint for the actions, a split
# for the keys) cost about as much as the fully observable maze's step itself. Drawn in
# blocks (inside the timed program all the same), they leave the timed step mostly the
# environment's own.
DRAW_BLOCK = 50


def draw_random_policy(space: Any, key: jax.Array, steps: int, batch: int) -> tuple[jax.Array, jax.Array]:
    """Uniformly random actions of ``space`` and independent step keys for ``steps`` steps
    of ``batch`` environments: (steps, batch, ...) each, one draw per kind."""
    k_act, k_step = jax.random.split(key)
    if isinstance(space, Discrete):
        actions = jax.random.randint(k_act, (steps, batch), 0, space.n, dtype=space.dtype)
    else:
        actions = jax.vmap(space.sample)(jax.random.split(k_act, steps * batch))
        actions = actions.reshape((steps, batch) + actions.shape[1:])
    return actions, jax.random.split(k_step, (steps, batch))


def make_rollout(env: Any, params: Any, batch: int, steps: int, consume_obs: bool = True):
    """train(key) -> totals of a random-policy rollout of ``batch`` envs for ``steps`` steps.

    ``consume_obs=False`` leaves the observation out of the outputs, so XLA drops its
    construction (benchmarks/profile_po_step.py times the step that way too)."""
    space = env.action_space(params)

    def step(state, xs):
        actions, keys = xs
        obs, state, reward, terminated, truncated, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            keys, state, actions, params
        )
        checksum = observation_checksum(obs) if consume_obs else jnp.zeros(())
        return state, (reward.sum(), (terminated | truncated).sum(), checksum)

    def run_block(state, key, n):
        return jax.lax.scan(step, state, draw_random_policy(space, key, n, batch))

    def rollout(key: jax.Array) -> dict[str, jax.Array]:
        k_reset, k_run, k_rest = jax.random.split(key, 3)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, batch), params)
        full, rest = divmod(steps, DRAW_BLOCK)
        outs = []
        if full:
            state, out = jax.lax.scan(
                lambda s, k: run_block(s, k, DRAW_BLOCK), state, jax.random.split(k_run, full)
            )
            outs.append(out)
        if rest:
            state, out = run_block(state, k_rest, rest)
            outs.append(out)
        rewards, ends, checksums = (sum(o[i].sum() for o in outs) for i in range(3))
        return {"reward_sum": rewards, "episodes": ends, "observation_checksum": checksums}

    return rollout


def gymnasium_steps_per_second(env_id: str, steps: int, seed: int = 0) -> float:
    """Steps/s of Gymnasium's own ``env_id`` (C MuJoCo) in a Python loop of random actions."""
    import gymnasium

    env = gymnasium.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - start
    env.close()
    return steps / seconds


@functools.lru_cache(maxsize=None)
def miniworld_frames_per_second(rooms: int, width: int, height: int, max_steps: int, steps: int,
                                seed: int = 0) -> float | str:
    """RGB-D frames/s of MiniWorld's maze (module docstring), or why it cannot run. Measured
    once per process and maze: every batch size of a setting is compared with the same run."""
    try:
        import pyglet

        pyglet.options["headless"] = True  # EGL: no X display needed
        import gymnasium
        import miniworld  # noqa: F401  (registers the MiniWorld-* ids)

        env = gymnasium.make("MiniWorld-MazeS3Fast-v0", num_rows=rooms, num_cols=rooms, obs_width=width,
                             obs_height=height, max_episode_steps=max_steps)
        env.reset(seed=seed)
    except Exception as e:  # noqa: BLE001  (not installed, no OpenGL, ...)
        return (f"MiniWorld not measured ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                "pip install -r benchmarks/requirements-miniworld.txt")
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        env.unwrapped.render_depth()
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - start
    env.close()
    return steps / seconds


def options_for(cfg: Configuration) -> dict[str, Any]:
    """The preset options with the setting's sub-table (``[presets.P.options.<setting>]``)
    applied over them."""
    merged = {k: v for k, v in cfg.options.items() if not isinstance(v, dict)}
    for k, v in cfg.options.items():
        if isinstance(v, dict) and k not in SETTINGS:
            raise ConfigError(f"env-speed: option table [{k}] must be named after a setting ({', '.join(SETTINGS)})")
    merged.update(cfg.options.get(cfg.setting, {}))
    return merged


# The run's counts and their defaults: steps and repeats of the timed program, the steps of
# Gymnasium's and MiniWorld's loops beside it.
COUNTS = {"steps": 200, "repeats": 3, "gym_steps": 2000, "miniworld_steps": 500}


def counts_of(cfg: Configuration) -> dict[str, int]:
    """``COUNTS`` with the configuration's options over them; each must be >= 1."""
    options = options_for(cfg)
    counts = {name: int(options.get(name, default)) for name, default in COUNTS.items()}
    bad = {name: n for name, n in counts.items() if n < 1}
    if bad:
        raise ConfigError("env-speed options: " + ", ".join(f"{k} must be >= 1, got {v}" for k, v in bad.items()))
    return counts


def validate_configuration(cfg: Configuration) -> None:
    """Bad counts (or option tables) fail before any configuration runs."""
    counts_of(cfg)


def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    from envs.registry import make
    from envs.wrappers import wrap

    options = counts_of(cfg)
    steps, repeats = options["steps"], options["repeats"]
    batch = batch_size(cfg.variant)
    name, kwargs = ENVIRONMENTS[cfg.setting]
    env, params = make(name, **kwargs)
    env = wrap(env, auto_reset=True, episode_statistics=True)
    run = ctx.run_seeds(make_rollout(env, params, batch, steps), cfg.seeds, repeats=repeats)
    dropped = ctx.run_seeds(make_rollout(env, params, batch, steps, consume_obs=False), cfg.seeds, repeats=repeats)
    n_seeds = len(cfg.seeds)
    sps = batch * steps * n_seeds / run.run_seconds
    metrics = [
        {
            "steps_per_second": sps,
            "episodes_per_second": float(run.outputs["episodes"][i]) / run.run_seconds * n_seeds,
            "compile_seconds": run.compile_seconds,
            "steps_per_second_obs_dropped": batch * steps * n_seeds / dropped.run_seconds,
            "compile_seconds_obs_dropped": dropped.compile_seconds,
        }
        for i in range(n_seeds)
    ]
    if "backend" in kwargs:
        gym_sps = gymnasium_steps_per_second(name, options["gym_steps"])
        for m in metrics:
            m.update(gymnasium_steps_per_second=gym_sps, ratio_to_gymnasium=sps / gym_sps)
    extras = {}
    if kwargs.get("backend") == "c" and _native.mujoco_enabled():
        # the baseline in the same process: the same rollout traced with the Python-callback step
        with _native.turned_off():
            callback = ctx.run_seeds(make_rollout(env, params, batch, steps), cfg.seeds, repeats=repeats)
        for m in metrics:
            m.update(steps_per_second_callback=batch * steps * n_seeds / callback.run_seconds,
                     ratio_to_callback=callback.run_seconds / run.run_seconds)
    if name == "Maze3D-v0" and _native.enabled():
        # the baseline in the same process: the same rollout traced with the XLA renderer
        with _native.turned_off():
            xla = ctx.run_seeds(make_rollout(env, params, batch, steps), cfg.seeds, repeats=repeats)
        for m in metrics:
            m.update(steps_per_second_xla_renderer=batch * steps * n_seeds / xla.run_seconds,
                     ratio_to_xla_renderer=xla.run_seconds / run.run_seconds)
    if name == "Maze3D-v0":
        mw = miniworld_frames_per_second(params.rooms, params.width, params.height, params.max_steps,
                                         options["miniworld_steps"])
        if isinstance(mw, str):
            ctx.progress(mw)
            extras["note"] = mw
        else:
            for m in metrics:
                m.update(miniworld_frames_per_second=mw, ratio_to_miniworld=sps / mw)
    return ConfigurationResult(metrics, run.compile_seconds, run.run_seconds, extras=extras)


def _si(x: float) -> str:
    """3 significant digits with a k / M suffix: 26.6, 9.41k, 1.25M."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if x >= scale:
            return f"{x / scale:.3g}{suffix}"
    return f"{x:.3g}"


def format_table(records: list[dict[str, Any]], suite: Any, preset_name: str) -> str:
    """Rows: environments; columns: batch sizes; cells: million steps/s (compile seconds)."""
    batches = sorted({batch_size(r["variant"]) for r in records})
    settings = list(dict.fromkeys(r["setting"] for r in records))
    cell = {(r["setting"], batch_size(r["variant"])): r for r in records}
    lines = [
        f"# env-speed ({preset_name} preset)",
        "",
        suite.description,
        "",
        "Environment steps per second, k = 1e3, M = 1e6 (compile seconds in brackets), one run",
        "of the CLI on the device in results.json; run time is the median of the preset's repeats.",
        "",
    ]

    def grid(text: Any, only: list[str] | None = None) -> list[str]:
        """Environments (``only`` these) x batch sizes, each cell ``text(record)`` ("-"
        without a record or text)."""
        rows = ["| environment | " + " | ".join(f"batch {b}" for b in batches) + " |", "|---|" + "---|" * len(batches)]
        for s in settings if only is None else only:
            cells = [text(cell[(s, b)]) if (s, b) in cell else None for b in batches]
            rows.append(f"| {s} | " + " | ".join("-" if c is None else c for c in cells) + " |")
        return rows

    def second_grid(metric: str, caption: list[str], text: Any) -> list[str]:
        """Another environments x batch sizes grid, of ``text(record)`` where the records have
        ``metric``, under its caption, for the environments measured so; nothing where none is."""
        measured = [s for s in settings if any(metric in r["metrics"] for r in records if r["setting"] == s)]
        if not measured:
            return []
        return ["", *caption, ""] + grid(lambda r: text(r) if metric in r["metrics"] else None, measured)

    lines += grid(lambda r: f"{_si(r['metrics']['steps_per_second'])} ({r['compile_seconds']:.1f})")
    lines += second_grid("steps_per_second_obs_dropped", [
        "The same steps with the observation dropped (XLA deletes its construction; how gymnax",
        "and Jumanji time their steps), same run; the first table is the one to plan by.",
    ], lambda r: _si(r["metrics"]["steps_per_second_obs_dropped"]))
    def against(reference: str, ratio: str, digits: int, caption: list[str], header: str) -> list[str]:
        """The settings measured beside a reference implementation: its figure (the same for
        every batch of a setting) and our batch's ratio to it, per batch size."""
        measured = [s for s in settings if any(reference in cell[(s, b)]["metrics"] for b in batches if (s, b) in cell)]
        if not measured:
            return []
        rows = ["", *caption, "", f"| {header} | " + " | ".join(f"ratio at batch {b}" for b in batches) + " |",
                "|---|---|" + "---|" * len(batches)]
        for s in measured:
            first = next(cell[(s, b)] for b in batches if (s, b) in cell)
            ratios = ["-" if (s, b) not in cell else f"{cell[(s, b)]['metrics'][ratio]:.{digits}f}" for b in batches]
            rows.append(f"| {s} | {first['metrics'][reference]:.0f} | " + " | ".join(ratios) + " |")
        return rows

    lines += second_grid("steps_per_second_xla_renderer", [
        "The same steps with the 3D mazes' XLA renderer (`envs.maze3d_render.render_xla`,",
        "traced with `JAXPLAN_NATIVE=0`) in place of the native CPU one, same run; in brackets",
        "the native renderer's speed-up over it.",
    ], lambda r: f"{_si(r['metrics']['steps_per_second_xla_renderer'])} ({r['metrics']['ratio_to_xla_renderer']:.1f}x)")
    lines += second_grid("steps_per_second_callback", [
        "The same steps of the C backend through its Python callback (`envs/mjx/c_physics.py`,",
        "traced with `JAXPLAN_NATIVE=0`) in place of the FFI step, same run; in brackets the FFI",
        "step's speed-up over it.",
    ], lambda r: f"{_si(r['metrics']['steps_per_second_callback'])} ({r['metrics']['ratio_to_callback']:.1f}x)")
    lines += against("gymnasium_steps_per_second", "ratio_to_gymnasium", 2, [
        "Against Gymnasium's C MuJoCo, same task, same machine, same run: our steps/s of the",
        "whole batch (mjx-: MJX physics, c-: C MuJoCo from the program) / Gymnasium steps/s",
        "of one environment in a Python loop.",
    ], "task | Gymnasium steps/s")
    lines += against("miniworld_frames_per_second", "ratio_to_miniworld", 1, [
        "Against MiniWorld's maze (OpenGL, one environment in a Python loop), same rooms and image",
        "size, same machine, same run: our RGB-D frames/s of the whole batch / MiniWorld's.",
    ], "maze | MiniWorld frames/s")
    return "\n".join(lines) + "\n"
