"""The ``eprogdr`` command line: ``synth``, ``eval``, ``gt-results``, ``train``, ``predict``, ``export``,
``calibrate``, ``train-detector``, ``detect``."""

from __future__ import annotations

import typer

from eprogdr import __version__
from eprogdr.cli_support import version_option
from eprogdr.detector.cli import detect_command, train_detector_command
from eprogdr.estimator.cli import calibrate_command, export_command, predict_command
from eprogdr.metrics.cli import eval_command, gt_results_command
from eprogdr.synth.cli import synth_command
from eprogdr.train.cli import train_command

app = typer.Typer(
    no_args_is_help=True, add_completion=False, help="EPRO-GDR: single-view 6D pose estimation."
)


@app.callback()
def main(version: bool = version_option("eprogdr", __version__)) -> None:
    """EPRO-GDR: single-view 6D pose estimation."""


app.command("synth")(synth_command)
app.command("eval")(eval_command)
app.command("gt-results")(gt_results_command)
app.command("train")(train_command)
app.command("predict")(predict_command)
app.command("train-detector")(train_detector_command)
app.command("detect")(detect_command)
app.command("export")(export_command)
app.command("calibrate")(calibrate_command)

if __name__ == "__main__":
    app()
