"""Profile one step of the partially observable maze (``MazePartial-v0``): where the time goes.

What it measures
----------------
Every *piece* below is a small jitted program with the harness of ``benchmarks.env_speed``:
``batch`` environments, ``jax.vmap`` over the batch inside a ``lax.scan`` over ``steps``
steps, a uniformly random action per env per step (one ``randint`` for the whole batch)
and a per-env key (``jax.random.split(k, batch)``) per step. Each piece calls the
environment's own functions (``envs.navigation.NavigationEnv`` methods, ``envs.visibility``,
``envs.wrappers``); nothing of the environment is reimplemented. Pieces:

- ``key_split``: a per-env ``jax.random.split``, which ``AutoReset.step`` does for
  environments whose step reads its key (the maze envs declare ``step_uses_key = False``,
  so it skips it for them);
- ``harness``: the scan, the key splits and the action draw only (the floor every other
  piece includes);
- ``full_po`` / ``full_fo``: env-speed's harness (observation dropped) on
  ``wrap(env, auto_reset=True, episode_statistics=True)`` (partially / fully observable),
  with the observation dropped, so XLA removes its construction as dead code (what
  env-speed timed before its harness summed the observation into its outputs);
- ``full_po_obs`` / ``full_fo_obs``: the same step with the returned observation consumed
  (summed into the outputs, as env-speed now does), as a policy would consume it;
- ``autoreset_po`` / ``stats_po``: the PO step under one wrapper layer only;
- ``step_po`` / ``step_fo``: ``env.step`` without the wrappers (no auto-reset, no stats);
- ``step_po_noloop``: ``env.step`` with ``loop_detection=False`` in the params, its new
  state and termination flags kept (piece harness: a digest of every state field goes to
  the output, since XLA deletes loop-carried values that no output depends on; with
  loop detection off, ``make_rollout``'s outputs no longer depend on the seen map, so
  that harness would silently drop the look);
- ``step_po_state``: ``env.step`` with only its new state kept (digest as above), so XLA
  drops reward, termination (incl. the loop test) and info;
- ``reset_po``: ``env.reset`` alone (level draw, start pose, first look);
- ``look``: ``NavigationEnv._look`` alone (wall-window gather, line-of-sight visibility,
  or-ing into the packed seen map, the "grew" test) at a random position;
- ``visibility``: the wall-window gather and ``envs.visibility.window_visibility_rows``
  only (the first half of ``_look``; ``look - visibility`` is the seen-map update);
- ``move``: ``NavigationEnv._is_legal`` for the drawn action's move;
- ``loop_check``: the loop-detection bookkeeping of ``step`` for the profiled loop rule:
  "repeat", ``envs.navigation.repeat_step`` at a random path length;
  "revisit", ``_pose_index``, ``_pose_bits``, the revisit bit test and the or into the
  visited words;
- ``observation_po``: ``NavigationEnv.get_obs`` (unpacking the seen rows into the
  (H, W, 3) float map), consumed.

Loop rule: every piece runs the environments with ``--loop-rule`` (default "repeat", the
environments' default; "revisit" is the bit-set rule that was the default when this profile
was first written).

Inputs that the pieces need besides the action (a position, a level) are drawn at random
per step, never carried unchanged, so XLA cannot hoist a piece out of the loop.

Timing: compile apart (``jax.jit(f).lower(key).compile()``), one warm-up call, then the
median of ``--repeats`` calls, each ``block_until_ready``; the repeats run round-robin over
the pieces so that load from other jobs is spread over all of them. Reported per batch-step (seconds for one
vmapped step of the whole batch), as a share of ``full_po``, and as million env-steps/s.
Optionally (on by default, ``--no-cost`` to skip) XLA's cost analysis of one compiled
batched step of each piece, alone (compiled on abstract inputs, no scan, since the
analysis counts a loop body once, and no harness), gives flops and bytes accessed per
env-step.

Run (CPU; takes a few minutes)::

    JAX_PLATFORMS=cpu .venv/bin/python -m benchmarks.profile_po_step
    JAX_PLATFORMS=cpu .venv/bin/python -m benchmarks.profile_po_step --batches 4096 64 --steps 300 --repeats 3

Writes ``<out>/po_profile.json`` (provenance, all timings) and ``<out>/po_profile.md``
(tables and a short conclusion); ``--out`` defaults to ``results/env-speed``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp

from benchmarks.env_speed import make_rollout
from envs import grid
from envs.bits import ROW_BITS, word_bit
from envs.loop_rule import LOOP_RULES
from envs.navigation import draw_index, repeat_step
from envs.registry import make
from envs.visibility import window_visibility_rows
from envs.wrappers import wrap
from jaxplan.runner.provenance import provenance
from jaxplan.runner.results import atomic_write_text

REPO = Path(__file__).resolve().parents[1]

# piece -> description (table order)
PIECES: dict[str, str] = {
    "full_po": "PO step + AutoReset + EpisodeStatistics (env-speed harness, obs dropped)",
    "full_po_obs": "same, observation consumed",
    "autoreset_po": "PO step + AutoReset only (obs dropped)",
    "stats_po": "PO step + EpisodeStatistics only (obs dropped)",
    "step_po": "PO env.step, no wrappers (obs dropped)",
    "step_po_noloop": "PO env.step, loop_detection=False, state + terminated kept",
    "step_po_state": "PO env.step, only the new state kept (reward/terminated/truncated/info dropped)",
    "reset_po": "PO env.reset (obs dropped)",
    "look": "_look: window gather + visibility + seen-map update",
    "visibility": "window gather + window_visibility_rows only",
    "move": "_is_legal (the move's legality)",
    "loop_check": "loop detection bookkeeping of the profiled loop rule (alone)",
    "observation_po": "get_obs (unpack seen rows to (H,W,3) float map), consumed",
    "key_split": "per-env jax.random.split(key), consumed (AutoReset skips it for the maze envs)",
    "harness": "scan + key splits + action draw only",
    "full_fo": "FO step + AutoReset + EpisodeStatistics (env-speed harness, obs dropped)",
    "full_fo_obs": "same, observation consumed",
    "step_fo": "FO env.step, no wrappers (obs dropped)",
}


def _obs_rollout(env: Any, params: Any, batch: int, steps: int) -> Callable:
    """env-speed's program (``benchmarks.env_speed.make_rollout``), observation consumed."""
    return make_rollout(env, params, batch, steps, consume_obs=True)


def _dropped_rollout(env: Any, params: Any, batch: int, steps: int) -> Callable:
    """The same program with the observation dropped (what the "obs dropped" rows time)."""
    return make_rollout(env, params, batch, steps, consume_obs=False)


def _piece_rollout(init: Callable, piece: Callable, batch: int, steps: int, n_actions: int) -> Callable:
    """Scan harness for an isolated piece.

    ``init(keys) -> carry`` (batched); ``piece(carry, key, action, u) -> (carry, scalar)``
    per env, vmapped; ``u`` is a per-env uint32 random word (for positions/levels).
    """

    def rollout(key):
        k_init, k_run = jax.random.split(key)
        carry = init(jax.random.split(k_init, batch))

        def body(c, _):
            carry, key = c
            key, k_act, k_step = jax.random.split(key, 3)
            actions = jax.random.randint(k_act, (batch,), 0, n_actions)
            keys = jax.random.split(k_step, batch)
            carry, out = jax.vmap(piece)(carry, keys, actions)
            return (carry, key), out.sum()

        _, outs = jax.lax.scan(body, (carry, k_run), None, length=steps)
        return outs.sum()

    return rollout


def _rand_pos(key: jax.Array, H: int, W: int, num_levels: int = 1) -> tuple[jax.Array, jax.Array]:
    """A (position, level) from a per-env key, by the env's own cheap key hash
    (``envs.navigation.draw_index``: a few integer ops, no threefry evaluation)."""
    i = draw_index(key, H * W * num_levels)
    cell = i % (H * W)
    return jnp.stack([cell // W, cell % W]).astype(jnp.int32), (i // (H * W)).astype(jnp.int32)


def build_pieces(batch: int, steps: int, loop_rule: str = "repeat") -> dict[str, tuple[Callable, Callable, Callable]]:
    """piece -> (rollout(key) for timing, init(keys) -> batched carry, per-env piece(carry, key, action))."""
    env_po, params_po = make("MazePartial-v0", loop_rule=loop_rule)
    _, params_po_noloop = make("MazePartial-v0", loop_detection=False, loop_rule=loop_rule)
    env_fo, params_fo = make("Maze-v0", loop_rule=loop_rule)
    _, H, W = params_po.walls.shape
    R = params_po.view_radius
    n = env_po.num_actions
    wrapped_po = wrap(env_po, auto_reset=True, episode_statistics=True)
    wrapped_fo = wrap(env_fo, auto_reset=True, episode_statistics=True)

    def reset_states(env, params):
        return lambda keys: jax.vmap(env.reset, in_axes=(0, None))(keys, params)[1]

    # --- isolated pieces: (init, per-env piece) -----------------------------------------
    def digest(state):
        # Depends on every state field: XLA drops loop-carried values no output needs.
        if state.visited is not None:
            loop_state = state.visited.sum()
        else:
            loop_state = sum(x.astype(jnp.uint32).sum() for x in jax.tree.leaves(state.repeat))
        words = (state.seen.sum() ^ loop_state).astype(jnp.int32)
        return words + state.pose.sum() + state.time + state.level

    def state_piece(state, key, action):
        _, state, _, _, _, _ = env_po.step(key, state, action, params_po)
        return state, digest(state)

    def noloop_piece(state, key, action):
        _, state, _, terminated, truncated, _ = env_po.step(key, state, action, params_po_noloop)
        return state, digest(state) + (terminated | truncated)

    def reset_piece(carry, key, action):
        _, state = env_po.reset(key, params_po)
        return carry ^ state.seen, digest(state)

    def look_piece(state, key, action):
        pos, _ = _rand_pos(key, H, W)
        seen, grew = env_po._look(params_po, state.level, state.seen, pos)
        return state.replace(seen=seen), grew.astype(jnp.int32)

    def visibility_piece(acc, key, action):
        # The wall window of _look (the same gather and shift), then the visibility rule.
        pos, level = _rand_pos(key, H, W, params_po.num_levels)
        col = pos[1].astype(jnp.uint32)
        mask = jnp.uint32((1 << (2 * R + 1)) - 1)
        walls = jnp.stack([(params_po.wall_rows[level, pos[0] + i] >> col) & mask for i in range(2 * R + 1)])
        visible = window_visibility_rows(walls, R)
        return acc ^ visible, visible.sum().astype(jnp.int32)

    def move_piece(state, key, action):
        delta = jnp.asarray(grid.MOVES)[jnp.clip(action, 0, grid.NUM_ACTIONS - 1)]
        pos, _ = _rand_pos(key, H, W)
        legal = env_po._is_legal(params_po, state.level, pos, delta)
        return state, legal.astype(jnp.int32)

    def repeat_loop_piece(state, key, action):
        pose, _ = _rand_pos(key, H, W)
        index = env_po._pose_index(pose, H, W)
        n = 1 + (index + action) % params_po.max_steps  # a path length that varies per step
        repeat, loop = repeat_step(state.repeat, index, n)
        return state.replace(repeat=repeat), loop.astype(jnp.int32)

    def loop_piece(state, key, action):
        if loop_rule == "repeat":
            return repeat_loop_piece(state, key, action)
        pose, _ = _rand_pos(key, H, W)
        pose_bits = env_po._pose_bits(pose, H, W)
        index = env_po._pose_index(pose, H, W)
        revisit = word_bit(state.visited[index // ROW_BITS], index % ROW_BITS)
        visited = jnp.where(action == 0, jnp.zeros_like(state.visited), state.visited) | pose_bits
        return state.replace(visited=visited), revisit.astype(jnp.int32)

    def obs_piece(state, key, action):
        # Vary the state so the observation cannot be hoisted: a random pose and seen word.
        pose, _ = _rand_pos(key, H, W)
        state = state.replace(pose=pose, seen=state.seen ^ (pose[1] & 1).astype(jnp.uint32))
        obs = env_po.get_obs(state, params_po)
        return state, obs["map"].sum() + obs["pose"].sum()

    def split_piece(acc, key, action):
        step_key, reset_key = jax.random.split(key)  # AutoReset.step's, where the step reads its key
        d = jax.random.key_data(step_key).sum() + jax.random.key_data(reset_key).sum()
        return acc + action, d.astype(jnp.int32)

    def harness_piece(acc, key, action):
        pos, level = _rand_pos(key, H, W, params_po.num_levels)  # the pieces' input draw
        return acc + action, pos.sum() + level

    zeros_seen = lambda keys: jnp.zeros((keys.shape[0], H + 2 * R), jnp.uint32)
    zeros_vis = lambda keys: jnp.zeros((keys.shape[0], 2 * R + 1), jnp.uint32)
    zeros_i = lambda keys: jnp.zeros((keys.shape[0],), jnp.int32)
    isolated = {
        "step_po_noloop": (reset_states(env_po, params_po_noloop), noloop_piece),
        "step_po_state": (reset_states(env_po, params_po), state_piece),
        "reset_po": (zeros_seen, reset_piece),
        "look": (reset_states(env_po, params_po), look_piece),
        "visibility": (zeros_vis, visibility_piece),
        "move": (reset_states(env_po, params_po), move_piece),
        "loop_check": (reset_states(env_po, params_po), loop_piece),
        "observation_po": (reset_states(env_po, params_po), obs_piece),
        "key_split": (zeros_i, split_piece),
        "harness": (zeros_i, harness_piece),
    }

    # --- the same pieces as per-env step functions, for the cost analysis ------------------
    def env_piece(env, params, consume_obs=False):
        def piece(state, key, action):
            obs, state, reward, _, _, _ = env.step(key, state, action, params)
            extra = obs["map"].sum() + obs["pose"].sum() if consume_obs else 0.0
            return state, reward + extra
        return piece

    env_steps = {
        "full_po": (wrapped_po, params_po, False, _dropped_rollout),
        "full_po_obs": (wrapped_po, params_po, True, _obs_rollout),
        "autoreset_po": (wrap(env_po, auto_reset=True, episode_statistics=False), params_po, False, _dropped_rollout),
        "stats_po": (wrap(env_po, auto_reset=False, episode_statistics=True), params_po, False, _dropped_rollout),
        "step_po": (env_po, params_po, False, _dropped_rollout),
        "full_fo": (wrapped_fo, params_fo, False, _dropped_rollout),
        "full_fo_obs": (wrapped_fo, params_fo, True, _obs_rollout),
        "step_fo": (env_fo, params_fo, False, _dropped_rollout),
    }
    out: dict[str, tuple[Callable, Callable, Callable]] = {}
    for name, (env, params, consume, harness) in env_steps.items():
        out[name] = (harness(env, params, batch, steps), reset_states(env, params), env_piece(env, params, consume))
    for name, (init, piece) in isolated.items():
        out[name] = (_piece_rollout(init, piece, batch, steps, n), init, piece)
    return {k: out[k] for k in PIECES}


def _cost(compiled: Any) -> dict[str, float] | None:
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - optional, backend dependent
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost:
        return None
    return {"flops": float(cost.get("flops", 0.0)), "bytes_accessed": float(cost.get("bytes accessed", 0.0))}


def step_cost(init: Callable, piece: Callable, batch: int) -> dict[str, float] | None:
    """XLA cost of one batched step of ``piece`` alone: compiled on abstract inputs (the
    batched carry, per-env keys, actions), so the program that makes them is not counted."""
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), batch))
    carry = jax.eval_shape(init, keys)
    actions = jax.ShapeDtypeStruct((batch,), jnp.int32)
    try:
        compiled = jax.jit(jax.vmap(piece)).lower(carry, keys, actions).compile()
    except Exception as error:  # noqa: BLE001 - optional
        print(f"cost analysis failed: {error}", file=sys.stderr)
        return None
    return _cost(compiled)


def time_pieces(built: dict[str, tuple[Callable, Callable, Callable]], names: list[str], batch: int,
                steps: int, repeats: int, cost: bool) -> dict[str, dict[str, Any]]:
    """Compile every piece (timed apart), warm each up, then run the repeats round-robin
    (repeat r of every piece before repeat r + 1 of any), so that a change in the machine's
    load during the profile hits all pieces alike instead of a few."""
    key = jax.random.key(0)
    compiled, rows = {}, {}
    for name in names:
        t0 = time.perf_counter()
        compiled[name] = jax.jit(built[name][0]).lower(key).compile()
        rows[name] = {"compile_seconds": time.perf_counter() - t0, "run_seconds": []}
        jax.block_until_ready(compiled[name](key))  # warm-up call
    for r in range(repeats):
        k = jax.random.key(r + 1)
        for name in names:
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[name](k))
            rows[name]["run_seconds"].append(time.perf_counter() - t0)
    for name in names:
        rec = rows[name]
        runs = rec["run_seconds"]
        run_s = statistics.median(runs)
        rec.update({
            "median_run_seconds": run_s,
            "spread": (max(runs) - min(runs)) / run_s,  # (max - min) / median over repeats
            "seconds_per_batch_step": run_s / steps,
            "env_steps_per_second": batch * steps / run_s,
        })
        if cost:
            _, init, piece = built[name]
            c = step_cost(init, piece, batch)
            rec["cost_per_env_step"] = None if c is None else {k: v / batch for k, v in c.items()}
    return rows


def _fmt_cost(rec: dict[str, Any], field: str) -> str:
    c = rec.get("cost_per_env_step")
    if not c:
        return "-"
    return f"{c[field]:.0f}"


def conclusion(results: dict[str, dict[str, dict[str, Any]]], big: int) -> list[str]:
    r = results[str(big)]
    per = {k: v["seconds_per_batch_step"] for k, v in r.items()}
    full = per["full_po"]
    h = per["harness"]
    lines = []

    def share(x: float) -> str:
        return f"{100 * x / full:.0f}%"

    lines.append(
        f"At batch {big} the wrapped PO step takes {full * 1e3:.3f} ms per batch-step "
        f"({r['full_po']['env_steps_per_second'] / 1e6:.2f} M steps/s), "
        f"{full / per['full_fo']:.2f}x the FO step ({per['full_fo'] * 1e3:.3f} ms)."
    )
    reset_net, split_net = per["reset_po"] - h, per["key_split"] - h
    rest = per["autoreset_po"] - per["step_po"] - reset_net
    lines.append(
        f"Harness floor (scan, key splits, action draw): {share(h)}. "
        f"Unwrapped PO step: {share(per['step_po'])}; PO step + AutoReset only: {share(per['autoreset_po'])}; "
        f"PO step + EpisodeStatistics only: {share(per['stats_po'])} (the stats layer is a few adds and selects). "
        f"AutoReset adds {share(per['autoreset_po'] - per['step_po'])} over the bare step: the reset it "
        f"computes on every step (lazy=False) costs {share(reset_net)} alone, and the remaining "
        f"{share(rest)} is the tree_select of the states and the composition in one program. It splits no "
        f"key (the maze step declares step_uses_key = False); a per-env split would add about "
        f"{share(split_net)} (threefry per env, the cost draw_index avoids in reset)."
    )
    lines.append(
        f"Inside the bare step: with only the new state kept (a digest of every field) it costs "
        f"{share(per['step_po_state'])}, with loop_detection=False (state + terminated kept) "
        f"{share(per['step_po_noloop'])}, against {share(per['step_po'])} for env-speed's step_po "
        f"(everything live); compare them with the spread column before reading a difference."
    )
    lines.append(
        f"Isolated pieces, net of the harness: _look (visibility + seen update) {share(per['look'] - h)}, "
        f"of which the window gather + visibility rule is {share(per['visibility'] - h)}; "
        f"the move legality {share(per['move'] - h)}; loop bookkeeping alone {share(per['loop_check'] - h)}. "
        f"The wrapped step runs _look twice per step (in step and in the every-step reset)."
    )
    lines.append(
        f"Consuming the observation (env-speed now does; with it dropped XLA removes its construction) "
        f"raises the wrapped PO step to {share(per['full_po_obs'])} "
        f"(observation alone, net of harness: {share(per['observation_po'] - h)}); "
        f"FO with observation: {share(per['full_fo_obs'])}."
    )
    return lines


def to_markdown(data: dict[str, Any]) -> str:
    out = [
        "# Profile of one partially observable maze step (MazePartial-v0)",
        "",
        f"Device: {data['provenance']['device']['platform']} ({data['provenance']['device']['cpu']}, "
        f"{data['provenance']['device']['cpu_count']} cores, load average at start "
        f"{data['provenance']['device']['load_average_at_start']}); commit "
        f"{data['provenance']['git_commit'][:12]} (dirty: {data['provenance']['git_dirty']}).",
        f"Loop rule {data.get('loop_rule', 'revisit')!r}. Steps {data['steps']}, median of "
        f"{data['repeats']} repeats, compile time apart. "
        "Share = seconds per batch-step / those of full_po at the same batch; spread = (max - min) / "
        "median of the repeats (repeats run round-robin over the pieces). Every piece "
        "includes the harness (see the harness row). flops / bytes: XLA cost analysis of one "
        "compiled batched step of the piece alone (inputs abstract, no scan, no harness), per env-step; "
        "bytes include reading the level bank (a constant), so they fall with the batch.",
        f"Command: `{data['provenance']['command']}`; finished {data['finished']}.",
        "",
    ]
    for b, rows in data["results"].items():
        full = rows["full_po"]["seconds_per_batch_step"]
        out += [
            f"## batch {b}",
            "",
            "| piece | what | s / batch-step | share of full_po | M steps/s | spread | compile s | flops / env-step | bytes / env-step |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, rec in rows.items():
            s = rec["seconds_per_batch_step"]
            out.append(
                f"| {name} | {PIECES[name]} | {s:.3e} | {100 * s / full:.0f}% | "
                f"{rec['env_steps_per_second'] / 1e6:.2f} | {100 * rec['spread']:.0f}% | {rec['compile_seconds']:.2f} | "
                f"{_fmt_cost(rec, 'flops')} | {_fmt_cost(rec, 'bytes_accessed')} |"
            )
        out.append("")
    out += ["## Conclusion", ""] + [f"- {line}" for line in data["conclusion"]] + [""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[4096, 64])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "results" / "env-speed")
    parser.add_argument("--pieces", nargs="+", default=None, choices=list(PIECES), help="subset (default: all)")
    parser.add_argument("--no-cost", action="store_true", help="skip XLA cost analysis")
    parser.add_argument("--loop-rule", choices=LOOP_RULES, default="repeat", help="the environments' loop rule")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or min(args.batches) < 1:
        parser.error("steps, repeats and batches must be >= 1")
    pieces = args.pieces or list(PIECES)
    for needed in ("full_po",):
        if needed not in pieces:
            pieces.insert(0, needed)

    prov = provenance(sys.argv if argv is None else ["profile_po_step", *argv])
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for batch in args.batches:
        built = build_pieces(batch, args.steps, args.loop_rule)
        rows = time_pieces(built, pieces, batch, args.steps, args.repeats, not args.no_cost)
        for name, rec in rows.items():
            print(f"batch {batch:6d} {name:15s} {rec['seconds_per_batch_step']:.3e} s/batch-step "
                  f"{rec['env_steps_per_second'] / 1e6:7.2f} M/s  compile {rec['compile_seconds']:.2f}s "
                  f"spread {100 * rec['spread']:.0f}%", flush=True)
        results[str(batch)] = rows

    data: dict[str, Any] = {
        "benchmark": "profile_po_step",
        "env": "MazePartial-v0 (contrast: Maze-v0)",
        "steps": args.steps,
        "repeats": args.repeats,
        "loop_rule": args.loop_rule,
        "batches": args.batches,
        "pieces": {k: PIECES[k] for k in pieces},
        "provenance": prov,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": results,
    }
    complete = all(p in pieces for p in PIECES)
    data["conclusion"] = conclusion(results, max(args.batches)) if complete else ["(subset of pieces: no conclusion)"]
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "po_profile.json", json.dumps(data, indent=2, default=str) + "\n")
    atomic_write_text(args.out / "po_profile.md", to_markdown(data))
    print("\n".join(data["conclusion"]))
    print(f"wrote {args.out / 'po_profile.json'} and {args.out / 'po_profile.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
