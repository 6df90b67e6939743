"""The README's "From Python" example runs as written."""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import ROOT


def _example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("### From Python", 1)
    assert len(section) == 2, "README.md has no '### From Python' section"
    m = re.search(r"```python\n(.*?)```", section[1], re.S)
    assert m, "the From Python section has no python code block"
    return m.group(1)


def test_readme_example_is_five_lines_and_runs(tmp_path):
    code = _example()
    assert len(code.strip().splitlines()) == 5, code
    # A fresh interpreter in an empty directory: nothing from the tests leaks in.
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "bytes instead of 36864" in out.stdout, out.stdout
