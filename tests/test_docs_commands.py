"""Every ``bash`` block of the docs runs as written (``tests/test_readme_commands.py`` does the README).

A page's ``bash`` blocks run in order as one script (``set -euo pipefail``) in an empty folder, with the
virtual environment's ``bin/`` first on PATH, as a reader would paste them. Blocks that cannot run
here (option synopses, real datasets that are not shipped, runs of hours) are ``console`` blocks:
illustrative only, and kept few. One substitution: ``sceneopt view`` opens a window, so it runs with
``--help`` (``tests/test_sceneopt_cli_view.py`` covers the viewer).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BIN = Path(sys.executable).parent

#: Pages whose bash blocks another test runs (with what it changes, and why).
ELSEWHERE = {
    "training.md": "tests/test_docs_training.py (tiny configurations in place of the real ones)",
}
#: Pages not yet runnable as written, each with what is missing (an entry here is a to-do).
NOT_YET: dict[str, str] = {}

_BLOCK = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)
# A word in capitals (DIR, DATA, OUT, IMAGES, CKPT) is a placeholder; NAME=value is an environment variable.
_PLACEHOLDER = re.compile(r"(?<![\w$/.-])[A-Z][A-Z0-9_]{2,}\b(?!=)")
# The shell function stands in for `sceneopt view`, which would open a window.
_PREAMBLE = """set -euo pipefail
sceneopt() { if [ "${1:-}" = view ]; then command sceneopt "$@" --help; else command sceneopt "$@"; fi; }
"""


def bash_blocks(page: str) -> list[str]:
    return _BLOCK.findall((DOCS / page).read_text())


def _code(block: str) -> str:
    """The block without its comments (whole-line ones and trailing `  # ...`)."""
    lines = (re.sub(r"(^|\s)#.*$", "", ln) for ln in block.splitlines())
    return "\n".join(ln for ln in lines if ln.strip())


PAGES = sorted(p.name for p in DOCS.glob("*.md") if bash_blocks(p.name))
RUN_HERE = [p for p in PAGES if p not in ELSEWHERE and p not in NOT_YET]


def test_pages_with_bash_blocks_are_found():
    # The pages this test was written against; a new page with bash blocks lands in RUN_HERE.
    assert {"estimator.md", "getting_started.md", "sceneopt.md", "synth.md"} <= set(RUN_HERE)
    for page in (*ELSEWHERE, *NOT_YET):
        gone = (DOCS / page).is_file() and page not in PAGES
        assert not gone, f"{page} no longer has bash blocks: drop its entry"


@pytest.mark.parametrize("page", RUN_HERE)
def test_bash_blocks_are_concrete(page):
    """No placeholders (DIR, DATA, ...), optional [--flags] or `...` in a block that claims to run."""
    for block in bash_blocks(page):
        code = _code(block)
        words = _PLACEHOLDER.findall(code)
        assert not words, f"{page}: placeholders {words} in\n{block}"
        assert not re.search(r"\[--|\.\.\.", code), f"{page}: an option synopsis is a console block:\n{block}"


@pytest.mark.slow
@pytest.mark.parametrize("page", RUN_HERE)
def test_bash_blocks_run_as_written(page, tmp_path):
    script = "\n".join(bash_blocks(page))
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        ["bash", "-c", _PREAMBLE + script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    assert r.returncode == 0, f"{page}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
