"""The code digest in cache keys follows the source text of the modules it names."""

import sys

from jaxplan.code_digest import source_digest


def test_digest_changes_with_the_source_and_only_with_it(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "digest_probe_a.py").write_text("X = 1\n")
    (tmp_path / "digest_probe_b.py").write_text("Y = 2\n")
    names = ("digest_probe_a", "digest_probe_b")
    first = source_digest(names)
    assert source_digest(tuple(reversed(names))) == first  # the order named does not matter
    assert source_digest(names[:1]) != first
    (tmp_path / "digest_probe_a.py").write_text("X = 2\n")
    source_digest.cache_clear()  # one process computes a digest once; a new process reads the files again
    assert source_digest(names) != first
    (tmp_path / "digest_probe_a.py").write_text("X = 1\n")
    source_digest.cache_clear()
    assert source_digest(names) == first
    assert "digest_probe_a" not in sys.modules  # found, not imported
