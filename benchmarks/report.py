"""The HTML report's cost against the pipeline's (issue: < 10 % of `make stages`' stage time).

Needs the sample workspace (`make stages`). The stage time is the run's wall clock as the ledger
has it (first start to last end over every stage's items); the report is built from scratch into a
temporary folder, then again with nothing changed.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from stereourban.ledger import Ledger
from stereourban.report.site import build_report
from stereourban.workspace import Workspace


def bench(workspace: str = "data/sample") -> dict:
    ws = Workspace(workspace)
    if not ws.ledger_path.is_file():
        return {}
    with Ledger(ws.ledger_path) as led:
        entries = led.entries()
    wall = max(e.started + e.seconds for e in entries) - min(e.started for e in entries)
    out = Path(tempfile.mkdtemp()) / "report"
    t0 = time.perf_counter()
    first = build_report(ws, out)
    t1 = time.perf_counter()
    again = build_report(ws, out)
    t2 = time.perf_counter()
    return {"workspace": workspace, "stage_wall_s": round(wall, 2), "report_s": round(t1 - t0, 2),
            "rerun_s": round(t2 - t1, 3), "share_of_stage_time": round((t1 - t0) / wall, 4),
            "clips": first["clips_built"], "rerun_built": again["clips_built"]}
