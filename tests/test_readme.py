"""Every ```python block of README.md runs as pasted, alone, in a fresh interpreter.

Each block runs in its own subprocess (``python -c BLOCK``; a ``>>>`` block as a doctest whose
printed output must match) with the working directory a scratch folder that links to the repo's
top-level entries, so relative paths resolve as in a clone (``configs/...``, ``torchmi/data/...``)
but whatever a block writes (``tm.save(..., "my_moe.ckpt")``) stays out of the repository. The
test id and the failure message give the block's line number in README.md.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced ```python block; ``line`` is the 1-based line of the
    opening fence."""
    blocks, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if re.match(r"^\s*```python\s*$", lines[i]):
            start, body = i + 1, []
            i += 1
            while i < len(lines) and not re.match(r"^\s*```\s*$", lines[i]):
                body.append(lines[i])
                i += 1
            blocks.append((start, "\n".join(body) + "\n"))
        i += 1
    return blocks


# what runs write: a block must not see (or write into) the outputs of earlier runs in the repo
_OUTPUTS = {"checkpoints", "logs", "runs", "lightning_logs"}
BLOCKS = python_blocks(README.read_text())

_DOCTEST = """
import doctest, sys
src = sys.stdin.read()
test = doctest.DocTestParser().get_doctest(src, {}, "README", "README.md", 0)
runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
runner.run(test)
sys.exit(1 if runner.failures else 0)
"""


def test_readme_has_python_blocks():
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize("line,code", BLOCKS, ids=[f"README.md:{line}" for line, _ in BLOCKS])
def test_readme_block_runs_in_a_fresh_interpreter(line, code, tmp_path):
    for entry in ROOT.iterdir():
        if not entry.name.startswith(".") and entry.name not in _OUTPUTS:
            (tmp_path / entry.name).symlink_to(entry)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    doctest = code.lstrip().startswith(">>>")
    cmd = [sys.executable, "-c", _DOCTEST] if doctest else [sys.executable, "-c", code]
    proc = subprocess.run(cmd, input=code if doctest else None, cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (
        f"README.md block at line {line} failed (exit {proc.returncode}) when run alone in a "
        f"fresh interpreter:\n--- block ---\n{code}--- stdout ---\n{proc.stdout[-3000:]}"
        f"--- stderr ---\n{proc.stderr[-3000:]}")
