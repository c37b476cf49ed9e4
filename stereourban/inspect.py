"""What happened to every video and clip: the ledger as a table or JSON."""

from __future__ import annotations

from typing import Any

from .ledger import PENDING, Ledger
from .manifest import ManifestError, load_manifest
from .workspace import Workspace

KEY_FIGURES = ("bytes", "layout", "eye", "fov_deg", "fps", "duration_s", "stereo_match_ratio", "how", "clips")


def clip_figures(figs: dict) -> str:
    """The few numbers that say whether a clip is good, by stage."""
    parts = []
    if "frames" in figs:
        parts.append(f"frames={figs['frames']}")
    if "start_s" in figs and "end_s" in figs:
        parts.append(f"span={figs['start_s']:g}-{figs['end_s']:g}s")
    dy = figs.get("residual_dy_px") or {}
    if dy.get("p90") is not None:
        parts.append(f"dy_p90={dy['p90']:.2f}px")
    mis = (figs.get("misalignment") or {}).get("euler_xyz_deg")
    if mis:
        parts.append("lens=" + ",".join(f"{v:+.2f}" for v in mis) + "deg")
    for k in ("score", "decision", "segments", "length_m"):
        if k in figs:
            parts.append(f"{k}={_fmt(figs[k])}")
    return " ".join(parts)


def workspace_report(ws: Workspace, stage_names: list[str]) -> dict[str, Any]:
    """Per video: each stage's status, reason and figures; clips nested under their video."""
    videos: dict[str, dict[str, Any]] = {}
    snapshot = ws.root / "manifest.csv"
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
        for name in stage_names:
            st = v["stages"].setdefault(name, {"status": PENDING})
            counts.setdefault(name, {}).setdefault(st["status"], 0)
            counts[name][st["status"]] += 1
        v["clips"] = list(v["clips"].values())
    return {"workspace": str(ws.root), "videos": list(videos.values()), "counts": counts}


def print_report(report: dict[str, Any], stage_names: list[str]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"workspace {report['workspace']}", show_lines=False)
    table.add_column("video / clip", style="bold")
    for name in stage_names:
        table.add_column(name)
    colour = {"done": "green", "filtered": "yellow", "failed": "red", "pending": "dim"}
    notes = []
    for v in report["videos"]:
        cells = []
        for name in stage_names:
            st = v["stages"].get(name, {"status": PENDING})
            figs = st.get("figures") or {}
            extra = " ".join(f"{k}={_fmt(figs[k])}" for k in KEY_FIGURES if k in figs)
            cells.append(f"[{colour.get(st['status'], 'white')}]{st['status']}[/] {extra}".strip())
            if st.get("reason"):
                notes.append((v["video_id"], name, st["status"], st["reason"]))
        table.add_row(v["video_id"], *cells)
        for c in v["clips"]:
            row = []
            for name in stage_names:
                st = c["stages"].get(name)
                row.append(f"[{colour.get(st['status'], 'white')}]{st['status']}[/] {clip_figures(st.get('figures') or {})}"
                           .strip() if st else "")
                if st and st.get("reason"):
                    notes.append((c["clip_id"], name, st["status"], st["reason"]))
            table.add_row(f"  {c['clip_id']}", *row)
    console.print(table)
    for item, stage, status, reason in notes:
        console.print(f"[{colour.get(status, 'white')}]{item} {stage} {status}:[/] {reason}", highlight=False)
    totals = ", ".join(f"{n}: " + " ".join(f"{k} {v}" for k, v in sorted(c.items())) for n, c in report["counts"].items())
    console.print(totals, highlight=False)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, int) and v > 10_000:
        return f"{v / 1e6:.1f}MB"
    return str(v)

