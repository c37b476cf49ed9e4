"""What happened to every video and clip: the ledger as a table or JSON.

The columns are the stages of the graph (``pipeline.GRAPH``), and each stage says which of its
figures matter (``Stage.summary``): nothing here knows a stage by name.
"""

from __future__ import annotations

import json

from typing import Any

from ..ledger import FAILED, FILTERED, PENDING, Ledger
from ..manifest import ManifestError, load_manifest
from ..workspace import Workspace

UPSTREAM = "upstream"  # an earlier stage filtered or failed the item: it will not run


def workspace_report(ws: Workspace, stages: list) -> dict[str, Any]:
    """Per video: each video stage's status, reason and figures; its clips nested with theirs.
    ``stages``: the graph's stages in order; counts are per item of the stage's kind."""
    videos: dict[str, dict[str, Any]] = {}
    snapshot = ws.manifest_path
    if snapshot.is_file():
        try:
            for s in load_manifest(snapshot):
                videos[s.video_id] = {"video_id": s.video_id, "url": s.url, "stages": {}, "clips": {}}
        except ManifestError:
            pass
    if ws.ledger_path.is_file():
        with Ledger(ws.ledger_path) as ledger:
            for e in ledger.entries():
                v = videos.setdefault(e.video_id, {"video_id": e.video_id, "url": "", "stages": {}, "clips": {}})
                rec = {"status": e.status, "reason": e.reason, "figures": e.figures, "seconds": round(e.seconds, 3),
                       "attempts": e.attempts}
                if e.kind == "clip":
                    v["clips"].setdefault(e.item, {"clip_id": e.item, "stages": {}})["stages"][e.stage] = rec
                else:
                    v["stages"][e.stage] = rec
    counts: dict[str, dict[str, int]] = {}
    for v in videos.values():
        v["clips"] = list(v["clips"].values())
        for c in v["clips"]:  # the rig as the odometry refined it, and how sure its scale is
            rp = ws.rig_path(c["clip_id"])
            if rp.is_file():
                c["rig"] = json.loads(rp.read_text())
        video_stopped = False
        for stage in stages:
            name, kind = stage.name, stage.kind
            items = [v] if kind == "video" else v["clips"]
            for it in items:
                st = it["stages"].get(name)
                if st is None:
                    # an item an earlier stage filtered or failed never reaches this one: not pending
                    stopped = video_stopped or any(x.get("status") in (FILTERED, FAILED) for x in it["stages"].values())
                    st = it["stages"][name] = {"status": UPSTREAM if stopped else PENDING, "reason": ""}
                counts.setdefault(name, {}).setdefault(st["status"], 0)
                counts[name][st["status"]] += 1
            if kind == "video" and v["stages"].get(name, {}).get("status") in (FILTERED, FAILED):
                video_stopped = True
    return {"workspace": str(ws.root), "videos": list(videos.values()), "counts": counts}


SYMBOL = {"done": "[green]done[/]", "filtered": "[yellow]filtered[/]", "failed": "[red]FAILED[/]", "pending": "[dim]pending[/]",
          UPSTREAM: "[dim]-[/]"}


def _words(stage, figures: dict[str, Any]) -> list[str]:
    return stage.summary(figures) if stage.summary is not None and figures else []


def print_report(report: dict[str, Any], stages: list) -> None:
    """A table: one row per video and per clip, a status per stage, then the latest figures."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if Console().is_terminal else 160)
    table = Table(title=f"workspace {report['workspace']}", show_lines=False)
    table.add_column("video / clip", style="bold", no_wrap=True)
    for stage in stages:
        table.add_column(stage.name, no_wrap=True)
    table.add_column("figures")
    notes = []
    for v in report["videos"]:
        rows = [(v["video_id"], v["stages"], "video")] + [(f"  {c['clip_id']}", c["stages"], "clip") for c in v["clips"]]
        for label, sts, kind in rows:
            cells, latest, every = [], [], []
            for stage in stages:
                name = stage.name
                if name not in sts and stage.kind != kind:
                    cells.append("")  # e.g. a video-level stage on a clip row
                    continue
                st = sts.get(name, {"status": PENDING})
                cells.append(SYMBOL.get(st["status"], st["status"]))
                if st["status"] not in (PENDING, UPSTREAM):
                    latest = _words(stage, st.get("figures") or {})
                    every += latest
                if st.get("reason"):
                    notes.append((label.strip(), name, st["status"], st["reason"]))
            # a video: its latest stage's figures; a clip: every stage's, in order
            table.add_row(label, *cells, " ".join(every if kind == "clip" else latest))
    console.print(table)
    colour = {"filtered": "yellow", "failed": "red"}
    for item, stage, status, reason in notes:
        console.print(f"[{colour.get(status, 'white')}]{item} {stage} {status}:[/] {reason}", highlight=False)
    totals = "; ".join(f"{n}: " + ", ".join(f"{v} {k}" for k, v in sorted(c.items())) for n, c in report["counts"].items())
    console.print(totals, highlight=False)
