"""The single-view baseline of a distribution file: each detection's mode, in its own image, as a
BOP19 results CSV (what one view alone would report; ``eprogdr eval`` scores it).

    .venv/bin/python examples/single_view_results.py distributions.npz results.csv
"""

from __future__ import annotations

import sys
from pathlib import Path

from eprogdr.bop.results import PoseEstimate, write_results_csv
from eprogdr.distribution import load_distributions


def main(dist_path: Path, out: Path) -> None:
    dets = load_distributions(dist_path)
    rows = [
        PoseEstimate(d.scene_id, d.im_id, d.distribution.obj_id, d.distribution.score, d.distribution.mode)
        for d in dets
    ]
    write_results_csv(out, rows)
    print(f"wrote {len(rows)} single-view estimates to {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: single_view_results.py DISTRIBUTIONS.npz RESULTS.csv")
    main(Path(sys.argv[1]), Path(sys.argv[2]))
