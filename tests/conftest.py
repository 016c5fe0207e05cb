import os
import signal
import sys
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
# Tests compile the same programs in many processes (the CLI runs in subprocesses) and on
# every run: a persistent XLA cache in the virtualenv, shared by them, saves compiling them
# again. Benchmarks do not use it by default, so the compile seconds they report are real
# compilations.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(sys.prefix) / "jax-cache-tests"))
# Every program, not only those over JAX's default one second of compile: the CLI tests run
# the same small programs in many short subprocesses, and each would compile them again.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
sys.path.insert(0, str(TESTS))


# Among the smoke runs: calvin-3d, the longest by far, first; calvin-collisions, which trains
# calvin-2d's smoke configuration again, last, so that it finds calvin-2d's compiled programs
# in the persistent cache instead of compiling them beside it.
SMOKE_ORDER = {"calvin-3d": -1, "calvin-collisions": 1}


def _order(item: pytest.Item) -> tuple[int, int]:
    if item.path.name == "test_smoke_benchmarks.py":
        suite = item.callspec.params.get("name") if hasattr(item, "callspec") else None
        return (0, SMOKE_ORDER.get(suite, 0))
    return (1 if item.get_closest_marker("xdist_group") else 2, 0)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The longest units of work go first, so that the test workers end on short tests
    instead of one worker finishing a long run while the other waits: the CLI smoke runs,
    then the groups of tests that one worker runs together (``xdist_group``)."""
    items.sort(key=_order)


def fixture_suite_text(module: str = "suite_fixture", seeds: int = 2, steps: int = 10) -> str:
    return f'''
name = "fixture"
description = "runner test suite"
module = "{module}"
[table]
metric = "loss"
[published.sgd.easy]
a = 0.5
[[smoke.checks]]
algorithm = "sgd"
setting = "easy"
variant = "a"
metric = "loss"
max = 100.0
[presets.smoke]
seeds = {seeds}
algorithms = ["sgd", "momentum"]
settings = ["easy", "hard"]
variants = ["a"]
[presets.smoke.options]
steps = {steps}
'''


@pytest.fixture
def suite_file(tmp_path: Path) -> Path:
    p = tmp_path / "fixture.toml"
    p.write_text(fixture_suite_text())
    return p


def named_leaves(tree) -> list[tuple[str, object]]:
    """(path, array) of every leaf of a pytree, e.g. a training run's outputs with the
    trained model's parameters inside: ``['model']['params']...``."""
    import jax

    return [(jax.tree_util.keystr(path), x) for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def cli_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(REPO), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    env.update(extra)
    return env


def cli_here(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    """``jaxplan.cli.main`` in the test process (bad-input cases need no interpreter of their
    own): its exit status, argparse's included, and what it wrote to stdout and stderr."""
    from jaxplan import cli

    previous = signal.getsignal(signal.SIGTERM)  # main() installs its own SIGTERM handler
    try:
        status = cli.main(list(args))
    except SystemExit as e:
        status = e.code
    finally:
        signal.signal(signal.SIGTERM, previous)
    out = capsys.readouterr()
    return status, out.out, out.err
