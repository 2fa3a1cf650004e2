"""The summary that ``sceneopt optimize`` prints: one row per scene, the notes, the files written."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.table import Table

if TYPE_CHECKING:
    from sceneopt.pipeline import SolvedScene


def print_summary(
    console: Console,
    solved: Sequence[SolvedScene],
    out: Path,
    rrd: bool,
    notes: Sequence[str] = (),
    files: Sequence[str] | None = None,
    verbose: bool = False,
) -> None:
    """The summary table of ``sceneopt optimize``, its notes and the files written (``files``: the
    names in ``out``; default ``optimize``'s). The objects not fused are one summary line, and with
    ``verbose`` one line each."""
    table = Table(title="sceneopt: scenes")
    # Short headers: the table must fit an 80-column terminal; the caption spells them out.
    table.caption = (
        "dets: detections (one per distribution, outliers included); fused: objects fused; unfused: "
        "objects too few views support (each view keeps its own estimate); own: detections of fused "
        "objects whose view dissents and keeps its own estimate; groups: view groups; "
        "skipped: views without detections; "
        "-/+: detections detached/attached by re-association; error: the factor graph's final error "
        "(½ Σ squared whitened residuals; a fit measure within one scene, lower is better); "
        "s: seconds (build + solve)"
    )
    for col in (
        "scene",
        "views",
        "dets",
        "fused",
        "unfused",
        "own",
        "groups",
        "skipped",
        "-/+",
        "error",
        "s",
    ):
        table.add_column(col, justify="right", no_wrap=True)
    for s in solved:
        r, e = s.report, s.estimate
        table.add_row(
            str(r.scene_id),
            str(r.n_views),
            str(r.n_detections),
            str(r.fused),
            str(len(r.unfused)),
            str(r.dissents),
            str(len(e.view_groups)),
            ",".join(map(str, r.skipped_views)) or "-",
            f"-{r.detached}/+{r.attached}",
            f"{e.final_error:.4g}",
            f"{s.seconds:.2f}",
        )
    console.print(table)
    for s in solved:
        for msg in s.report.messages:
            console.print(f"note: {msg}", style="yellow", markup=False, highlight=False)
    for msg in notes:
        console.print(f"note: {msg}", style="yellow", markup=False, highlight=False)
    fused = sum(s.report.fused for s in solved)
    unfused = sum(len(s.report.unfused) for s in solved)
    dissents = sum(s.report.dissents for s in solved)
    line = f"fused {fused} objects"
    if dissents:
        line += f" ({dissents} dissenting views keep their own estimate)"
    if unfused:
        line += (
            f"; {unfused} objects not fused (fewer views than --min-views support them): their views "
            "keep their own estimates"
        )
    console.print(line, markup=False, highlight=False)
    if verbose:
        for s in solved:
            for u in s.report.unfused:
                console.print(
                    f"  scene {s.report.scene_id}: object {u.object_index} (obj {u.obj_id}) not fused: "
                    f"{u.n_supporting} of its {u.n_views} views support the solved pose",
                    markup=False,
                    highlight=False,
                )
    elif unfused:
        console.print("  (--verbose lists them)", markup=False, highlight=False)
    if files is None:
        files = ["scene.json", "results.csv"] + (["scene.rrd"] if rrd else [])
    if files:
        console.print(f"wrote {', '.join(str(out / f) for f in files)}", markup=False, highlight=False)
