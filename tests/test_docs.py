"""Every documentation page's Python examples run as written (the one runner for docs/*.md).

Blocks of a page run in order in one namespace, in an empty folder, as a reader would paste them.
Where a page's comments say what the example prints or builds, ``CHECKS`` holds that as a test.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p.name for p in DOCS.glob("*.md"))


def _bop(ns: dict, out: str) -> None:
    assert "TestTarget(scene_id=0, im_id=0, obj_id=1, inst_count=1)" in out


def _metrics(ns: dict, out: str) -> None:
    for line in (
        "re 90.0 deg, te 0.0 mm",
        "ADD 100.0 mm, ADI 0.0 mm",
        "MSSD 0.0 mm, MSPD 0.00 px",
        "1.0 1.0",
        "AR 0.583, ADD(-S) 0.1d 1",
        "AR_MSSD",
    ):
        assert line in out


def _pnp(ns: dict, out: str) -> None:
    sol = ns["sol"]
    assert sol.T_cam_obj.shape == (8, 4, 4) and bool(sol.valid.all())
    assert sol.init_notes == ("",) * 8
    assert len(ns["dists"]) == 4
    levels = ns["levels"]
    assert levels.shape == (4,) and np.all((levels >= 0) & (levels <= 1 + 1e-9))


def _render(ns: dict, out: str) -> None:
    rendered = ns["out"]
    assert rendered.rgb.shape == (240, 320, 3) and rendered.amodal_masks.shape == (4, 240, 320)
    assert 0.0 < ns["visib_fract"] <= 1.0
    np.testing.assert_array_equal(ns["depth_mug"] > 0, rendered.amodal_masks[1])


def _concepts(ns: dict, out: str) -> None:
    # The page's AR table is what its example prints (it says so: deterministic).
    table = (DOCS / "concepts.md").read_text().split("It prints", 1)[1]
    documented = dict(re.findall(r"^\| ([a-z][^|]*?) \| ([01]\.\d{3}) \|$", table, re.M))
    printed = dict(re.findall(r"^(.+?)\s+AR (\d\.\d{3})$", out, re.M))
    assert len(documented) == 5 and documented == {k.strip(): v for k, v in printed.items()}


CHECKS: dict[str, Callable[[dict, str], None]] = {
    "bop.md": _bop,
    "concepts.md": _concepts,
    "metrics.md": _metrics,
    "pnp.md": _pnp,
    "render.md": _render,
}


def test_every_page_is_checked():
    assert set(PAGES) >= {
        "bop.md",
        "conventions.md",
        "index.md",
        "metrics.md",
        "pnp.md",
        "render.md",
        "sceneopt.md",
        "sceneopt_solver.md",
        "synth.md",
    }
    assert set(CHECKS) <= set(PAGES)


@pytest.mark.parametrize("page", PAGES)
def test_page_examples_run(page, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    text = (DOCS / page).read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, f"{page} has no Python example"
    namespace: dict = {"__name__": f"docs_{page}"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"{DOCS / page}:block{i}", "exec"), namespace)
    if page in CHECKS:
        CHECKS[page](namespace, capsys.readouterr().out)
