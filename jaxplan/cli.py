"""The ``jaxplan`` command line.

    jaxplan list
    jaxplan bench SUITE [SUITE ...] [--preset smoke|cpu|full] [--seeds N|A-B] [--out DIR] [--fresh]
    jaxplan report RESULTS [RESULTS_B] [--suite FILE]
    jaxplan evaluate RUN [--config LABEL] [--episodes-seed S] [--suite FILE] [--cache DIR]
    jaxplan render RUN [--config LABEL] [--out DIR] [--episodes-seed S] [--suite FILE] [--cache DIR]

RESULTS is a results folder (results/SUITE[/SUBFOLDER]) or its results.json: ``report``
rewrites its table.md and figures from results.json without running anything; with two,
it prints their comparison, configuration by configuration (nothing is written).
``evaluate`` and ``render`` load the models a run saved (RUN/models/, kept where the run
ran: ``jaxplan.runner.models``) and evaluate them again or write a video of an episode.

SUITE is a suite name (a file in benchmarks/), ``default`` (every default suite at its
bench preset, what ``make bench`` runs), ``all``, or a path to a suite .toml file.
Bad input gets one line on stderr and exit status 2; a run that stops using the CPU (a
deadlock, ``jaxplan.runner.watchdog``) one line and exit status 3.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from jaxplan.errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        raise UserError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxplan", description="Benchmarks for differentiable planners and option-discovery RL.")
    sub = p.add_subparsers(dest="command", metavar="{list,bench,report,evaluate,render}")
    sub.required = True
    sub.add_parser("list", help="list suites and their presets")
    b = sub.add_parser("bench", help="run suites and write results tables")
    b.add_argument("suites", nargs="+", metavar="SUITE", help="suite name, 'default', 'all', or a .toml path")
    b.add_argument("--preset", default=None, help="preset name (default: each suite's bench preset)")
    b.add_argument("--seeds", default=None, help="seeds, overriding the preset: N (seeds 0..N-1) or A-B (seeds A..B, both included)")
    b.add_argument("--out", default="results", help="output folder (default: results)")
    b.add_argument("--cache", default=None, help="dataset/checkpoint cache (default: $JAXPLAN_CACHE or ~/.cache/jaxplan)")
    b.add_argument("--fresh", action="store_true", help="start over: ignore a partial earlier run and its training checkpoints instead of resuming")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset option (TOML value; KEY may be TABLE.KEY for an option sub-table), e.g. --set epochs=3")
    b.add_argument("--tensorboard", default=None, metavar="DIR", help="also write the learning curves as TensorBoard event files under DIR")
    r = sub.add_parser("report", help="rewrite a results folder's table.md and figures from its results.json, "
                       "or compare two results of one suite")
    r.add_argument("results", nargs="+", metavar="RESULTS", help="results folder or results.json (one, or two to compare)")
    r.add_argument("--suite", default=None, help="suite .toml file, for a suite that is not in benchmarks/")
    r.add_argument("--tensorboard", default=None, metavar="DIR", help="also write the learning curves as TensorBoard event files under DIR")
    for name, text in (("evaluate", "evaluate a run's saved models again"),
                       ("render", "write a video of one episode of a run's saved model")):
        m = sub.add_parser(name, help=text)
        m.add_argument("run", metavar="RUN", help="results folder of a run made on this machine (it holds models/)")
        m.add_argument("--config", default=None, metavar="LABEL",
                       help="one configuration, ALGORITHM/SETTING/VARIANT (default: every saved one)")
        m.add_argument("--episodes-seed", default=None, metavar="S",
                       help="fresh evaluation episodes drawn from seed S (default: the run's own episodes)")
        m.add_argument("--suite", default=None, help="suite .toml file, for a suite that is not in benchmarks/")
        m.add_argument("--cache", default=None, help="dataset cache the run used (default: $JAXPLAN_CACHE or ~/.cache/jaxplan)")
        if name == "render":
            m.add_argument("--out", default=None, metavar="DIR", help="folder for the videos (default: RUN/videos)")
    return p


def _positive_int(text: str, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise UserError(f"{what} must be a positive integer, got {text!r}") from None
    if v < 1:
        raise UserError(f"{what} must be a positive integer, got {text!r}")
    return v


def _seed_list(text: str) -> tuple[int, ...]:
    """``N``: seeds 0..N-1; ``A-B``: seeds A..B, both included (e.g. a second draw, 5-9)."""
    first, dash, last = text.partition("-")
    if not dash:
        return tuple(range(_positive_int(text, "--seeds")))
    if not (first.isdigit() and last.isdigit()) or int(first) > int(last):
        raise UserError(f"--seeds must be a positive integer N or a range A-B with A <= B, got {text!r}")
    return tuple(range(int(first), int(last) + 1))


def _overrides(items: list[str]) -> dict[str, object]:
    """``--set KEY=VALUE`` items as options; VALUE is read as a TOML value (3, 0.5, true,
    "text", [1, 2]), and as a string when it is not one."""
    import re
    import tomllib

    out: dict[str, object] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not re.fullmatch(r"[A-Za-z_][\w-]*(\.[A-Za-z_][\w-]*)?", key):
            raise UserError(f"--set takes KEY=VALUE with KEY an option name (or TABLE.NAME), got {item!r}")
        try:
            out[key] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = text
    return out


def cmd_list() -> int:
    from jaxplan.runner.suites import all_suites

    for s in all_suites(check_module=False):
        flag = " [default]" if s.default else ""
        print(f"{s.name}{flag}: {s.description}")
        for name, p in s.presets.items():
            mark = " *" if name == s.bench_preset else ""
            print(f"    {name}{mark}: {len(p.configurations)} configurations x {len(p.seeds)} seeds"
                  + (f" - {p.description}" if p.description else ""))
    print("(* = the preset `jaxplan bench default` / `make bench` runs)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from jaxplan.runner.suites import all_suites, load_suite

    seeds = None if args.seeds is None else _seed_list(args.seeds)
    jobs = []
    for name in args.suites:
        if name in ("default", "all"):
            for s in all_suites():
                if name == "all" or s.default:
                    jobs.append((s, args.preset or s.bench_preset))
        else:
            s = load_suite(name)
            jobs.append((s, args.preset or s.bench_preset))
    overrides = _overrides(args.set)
    if overrides:
        jobs = [(s.with_options(preset, overrides), preset) for s, preset in jobs]
    for s, preset in jobs:  # validate everything before running anything
        s.preset(preset)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    if args.tensorboard is not None:
        from jaxplan.runner.tensorboard import check_log_dir

        check_log_dir(args.tensorboard)

    from jaxplan.runner.bench import run_suite
    from jaxplan.runner.seeds import init_distributed

    init_distributed()
    for s, preset in jobs:
        folder = run_suite(s, preset, out, seeds=seeds, fresh=args.fresh,
                           cache_dir=Path(args.cache) if args.cache else None, argv=["jaxplan", *sys.argv[1:]])
        if args.tensorboard is not None:
            _tensorboard(folder, s, args.tensorboard)
    return 0


def _tensorboard(folder: Path, suite, log_dir: str) -> None:
    from jaxplan.runner import report
    from jaxplan.runner.tensorboard import write_tensorboard

    runs, scalars = write_tensorboard(report.load_results(folder), suite, log_dir)
    print(f"wrote {scalars} curve points of {runs} runs as TensorBoard events under {log_dir}"
          if runs else f"no learning curves in {folder} to write under {log_dir}")


def cmd_report(args: argparse.Namespace) -> int:
    from jaxplan.runner import report

    if len(args.results) > 2:
        raise UserError(f"report takes one results folder, or two to compare; got {len(args.results)}")
    docs = [report.load_results(p) for p in args.results]  # every input checked before anything is written
    if args.tensorboard is not None:
        from jaxplan.runner.tensorboard import check_log_dir

        if len(docs) != 1:
            raise UserError("--tensorboard takes one results folder")
        check_log_dir(args.tensorboard)
    if len(docs) == 1:
        path = report.report(args.results[0], args.suite)
        print(f"wrote {path} and the figures beside it")
        if args.tensorboard is not None:
            _tensorboard(Path(docs[0]["_path"]).parent, report.suite_of(docs[0], args.suite), args.tensorboard)
        stale = report.stale_files(docs[0], report.suite_of(docs[0], args.suite))
        commit = str(docs[0].get("provenance", {}).get("git_commit", "?"))[:12]
        if stale is None:
            print(f"staleness unknown: the run's commit {commit} is not in this clone")
        elif stale:
            print(f"stale: {len(stale)} file(s) of the suite's code changed since the run's commit {commit}: "
                  + ", ".join(stale))
        else:
            print(f"current: the suite's code is as at the run's commit {commit}")
        return 0
    report.check_same_suite(docs[0], docs[1])
    suite = report.suite_of(docs[0], args.suite)
    print(report.compare(docs[0], docs[1], suite), end="")
    return 0


def _saved(args: argparse.Namespace) -> tuple[dict, object, Path, list[str], int | None]:
    """(results document, suite, run folder, labels to use, episodes seed) of an
    ``evaluate`` or ``render`` command, every input checked."""
    from jaxplan.runner import report
    from jaxplan.runner.models import saved_labels

    seed = None
    if args.episodes_seed is not None:
        if not args.episodes_seed.isdigit():
            raise UserError(f"--episodes-seed must be a non-negative integer, got {args.episodes_seed!r}")
        seed = int(args.episodes_seed)
    doc = report.load_results(args.run)
    suite = report.suite_of(doc, args.suite)
    if getattr(suite.module, f"{args.command}_saved", None) is None:
        raise UserError(f"jaxplan {args.command} does not serve suite {suite.name} (its module has no {args.command}_saved)")
    run_dir = Path(doc["_path"]).parent
    labels = saved_labels(run_dir)
    if not labels:
        raise UserError(f"{run_dir} has no saved models (jaxplan bench writes models/ where it runs; "
                        "committed results do not carry them)")
    if args.config is not None:
        if args.config not in labels:
            raise UserError(f"--config {args.config!r} has no saved model in {run_dir}; saved: {', '.join(labels)}")
        labels = [args.config]
    return doc, suite, run_dir, labels, seed


def _cache(args: argparse.Namespace) -> Path:
    from jaxplan.runner.bench import default_cache_dir

    return Path(args.cache) if args.cache else default_cache_dir()


def cmd_evaluate(args: argparse.Namespace) -> int:
    doc, suite, run_dir, labels, seed = _saved(args)
    for label in labels:
        out = suite.module.evaluate_saved(run_dir, label, episodes_seed=seed, cache_dir=_cache(args))
        metric, values = out["metric"], out["values"]
        recorded = {r["seed"]: r["metrics"].get(metric) for r in doc["records"]
                    if f"{r['algorithm']}/{r['setting']}/{r['variant']}" == label}
        line = (f"{label}: {metric} {sum(values) / len(values):.4f} over {len(values)} seeds, "
                f"{out['episodes']} episodes each (" + ", ".join(f"seed {s}: {v:.4f}" for s, v in zip(out["seeds"], values)) + ")")
        if seed is None and all(s in recorded for s in out["seeds"]):
            same = all(recorded[s] == v for s, v in zip(out["seeds"], values))
            line += "; the run's own episodes: " + ("equal to the recorded values" if same else
                                                    "DIFFERENT from the recorded " + ", ".join(f"{recorded[s]:.4f}" for s in out["seeds"]))
        print(line)
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    _, suite, run_dir, labels, seed = _saved(args)
    out = Path(args.out) if args.out is not None else run_dir / "videos"
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    for label in labels:
        for path in suite.module.render_saved(run_dir, label, out, episodes_seed=seed, cache_dir=_cache(args)):
            print(f"{label}: wrote {path}")
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    # SIGTERM (a job scheduler, `timeout`, `kill`) stops a sweep as Ctrl-C does: finished
    # configurations stay in the partial file, nothing is half written.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        args = _parser().parse_args(argv)
        if args.command == "list":
            return cmd_list()
        if args.command == "report":
            return cmd_report(args)
        if args.command == "evaluate":
            return cmd_evaluate(args)
        if args.command == "render":
            return cmd_render(args)
        return cmd_bench(args)
    except UserError as e:
        print(f"jaxplan: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxplan: interrupted; finished configurations are kept, rerun the same command to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
