"""The README's import example runs as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_leads_with_the_two_commands():
    text = README.read_text()
    first_block = text.split("```")[1]
    assert "make bench" in first_block and "make test" in first_block


# The examples train CALVIN and PPO, which the calvin-2d and soap-corridor smoke presets
# train in make test; that the README's code runs as written is checked by make test-all.
@pytest.mark.slow
def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {"__name__": "readme_example"})
