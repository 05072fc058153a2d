"""The report of a run directory: read it, compute the metrics, draw the pictures, write metrics.json.

Requires: ``deploy.rundir`` (the format), ``deploy.metrics`` (the figures) and ``deploy.plots`` (the
pictures; matplotlib is imported only there, when drawing). No zenoh: a report can be rebuilt
offline from a copied run directory with ``microfab report RUN_DIR``.

Provides:

- ``write_report(run_dir, params) -> Metrics``: writes gantt.png, trajectories.png, separation.png,
  inputs.png and metrics.json (``Metrics.model_dump_json(indent=2)``) into the run directory.
  Missing, empty or partly malformed files never raise: what can be computed is, and metrics.json
  lists what was missing under ``missing`` and what was skipped or could not be drawn under ``notes``.
- ``report_main(argv)``: the ``microfab report RUN_DIR`` entry point.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from deploy.metrics import Metrics, MetricsParams, RunSeries, compute_metrics
from deploy.plots import DEFAULT_DPI, write_report_pictures
from deploy.rundir import RunDir, write_text_atomic


@dataclass(frozen=True, kw_only=True)
class ReportParams:
    """How the metrics are computed and the pictures' resolution."""

    metrics: MetricsParams = field(default_factory=MetricsParams)
    dpi: int = DEFAULT_DPI


def write_report(run_dir: Path | str, params: ReportParams | None = None) -> Metrics:
    """Read a run directory and write its pictures and metrics.json; return the metrics.

    Requires: a directory (the files of ``deploy.rundir``; any may be missing or empty) whose
    ``RunWriter`` has been closed (or flushed): buffered rows are not on disk before that. Provides:
    each picture when there is something to draw (``Metrics.plots`` says which were written, skipped
    or failed, and why) and metrics.json. Raises only when the directory itself cannot be written.
    """
    p = params or ReportParams()
    rd = RunDir(Path(run_dir))
    rd.root.mkdir(parents=True, exist_ok=True)
    contents = rd.read()
    series = RunSeries.from_contents(contents)
    metrics = compute_metrics(contents, series, p.metrics)
    pictures = write_report_pictures(rd, contents, series, metrics, dpi=p.dpi)
    failed = [f"{name} could not be drawn: {o.reason}" for name, o in pictures.items() if o.status == "failed"]
    metrics = metrics.with_pictures(pictures, failed)
    write_text_atomic(rd.metrics, metrics.model_dump_json(indent=2) + "\n")
    return metrics


def report_main(argv: list[str] | None = None, *, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """``microfab report RUN_DIR``: rewrite the report of a run directory and write its summary to ``out``.

    Exit codes: 0 the run is ok, 1 the report was written but the run is not ok, 2 no such directory.
    """
    stdout = out if out is not None else sys.stdout
    stderr = err if err is not None else sys.stderr
    ap = argparse.ArgumentParser(prog="microfab report", description="rewrite the report of a run directory")
    ap.add_argument("run_dir", type=Path, help="directory written by `microfab run --out`")
    args = ap.parse_args(argv)
    if not args.run_dir.is_dir():
        stderr.write(f"microfab report: {args.run_dir} is not a directory\n")
        return 2
    metrics = write_report(args.run_dir)
    stdout.write(f"{metrics.summary()}\n  metrics: {RunDir(args.run_dir).metrics}\n")
    return 0 if metrics.ok else 1


if __name__ == "__main__":
    raise SystemExit(report_main())
