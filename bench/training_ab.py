"""A/B of training runs: their validation curves side by side, against the first run as the reference.

    .venv/bin/python bench/training_ab.py runs/demo/phase1 runs/ab_backbone_lr [RUN ...] [--markdown]

Reads each run folder's ``metrics.jsonl`` (``eprogdr train`` and ``eprogdr train-detector`` write one
object per log and validation step) and prints, for every validation step that any run reached, each
run's validation metrics (the estimator's coordinate L1, region cross-entropy and ADD(-S) 0.1d; the
detector's recall and precision) and the minutes of wall time since the run's first logged step. The last
rows give, per run, its median training speed (images per second over its log steps) and the
difference of each metric from the reference at the last step that both reached. Runs that share the
CPU with other jobs train slower: compare minutes only between runs that ran alone, steps always.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

METRICS = {
    "val/coord": "coord L1",
    "val/region": "region CE",
    "val/add_s_0.1d": "ADD(-S)",
    "val/recall": "recall",
    "val/precision": "precision",
}
"""The validation metrics shown, where a run logs them, and their column names."""


class RunError(ValueError):
    """A run folder without a readable ``metrics.jsonl``."""


def read_run(run_dir: Path) -> tuple[dict[int, dict[str, float]], float, float | None]:
    """A run's validation rows by step (each with ``minutes`` since its first logged step), and its
    first log time and median images per second (None: no log step carries it)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise RunError(f"{path}: no such file (expected the run folder of eprogdr train)")
    rows, speeds, t0 = {}, [], None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            step, t = int(d["step"]), float(d["time"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise RunError(f"{path}:{n}: expected a JSON object with step and time ({e})") from None
        t0 = t if t0 is None else min(t0, t)
        if "images_per_s" in d:
            speeds.append(float(d["images_per_s"]))
        vals = {k: float(d[k]) for k in METRICS if k in d}
        if vals:
            rows[step] = {**vals, "time": t}
    if t0 is None:
        raise RunError(f"{path}: empty")
    for r in rows.values():
        r["minutes"] = (r.pop("time") - t0) / 60
    return rows, t0, statistics.median(speeds) if speeds else None


def ab_rows(runs: list[Path]) -> tuple[list[str], list[list[str]]]:
    """The header and rows of the side-by-side table of ``runs`` (the first is the reference)."""
    data = [read_run(r) for r in runs]
    shown = [k for k in METRICS if any(k in row for rows, _, _ in data for row in rows.values())]
    header = ["step"]
    for i in range(len(runs)):
        tag = "ref" if i == 0 else f"#{i}"
        header += [f"{tag} {METRICS[k]}" for k in shown] + [f"{tag} min"]
    out = []
    for s in sorted({s for rows, _, _ in data for s in rows}):
        cells = [str(s)]
        for rows, _, _ in data:
            row = rows.get(s, {})
            cells += [f"{row[k]:.3f}" if k in row else "–" for k in shown]
            cells.append(f"{row['minutes']:.1f}" if row else "–")
        out.append(cells)
    ref_rows = data[0][0]
    speed = ["images/s"]
    delta = ["Δ vs ref, last common step"]
    for i, (rows, _, ips) in enumerate(data):
        speed += [""] * len(shown) + [f"{ips:.1f}" if ips is not None else "–"]
        common = sorted(set(rows) & set(ref_rows))
        if i == 0 or not common:
            delta += ["–"] * len(shown) + [""]
            continue
        last = common[-1]
        delta += [
            f"{rows[last][k] - ref_rows[last][k]:+.3f}" if k in rows[last] and k in ref_rows[last] else "–"
            for k in shown
        ] + [f"@{last}"]
    return header, [*out, speed, delta]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders; the first is the reference")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table instead")
    args = ap.parse_args(argv)
    try:
        header, rows = ab_rows(args.runs)
    except RunError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.markdown:
        for cells in [header, ["---:"] * len(header), *rows]:
            print("| " + " | ".join(cells) + " |")
        return 0
    table = Table(title=f"validation curves; reference: {args.runs[0]}")
    for h in header:
        table.add_column(h, justify="right")
    for cells in rows:
        table.add_row(*cells)
    Console(width=max(120, 12 * len(header))).print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
