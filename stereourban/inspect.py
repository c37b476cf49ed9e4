"""What happened to every video and clip: the ledger as a table or JSON."""

from __future__ import annotations

from typing import Any

from .ledger import FAILED, FILTERED, PENDING, Ledger

UPSTREAM = "upstream"  # an earlier stage filtered or failed the item: it will not run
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
    if "windows" in figs and "windows_kept" in figs:
        parts.append(f"kept={figs['windows_kept']}/{figs['windows']}win {figs.get('kept_s', 0):g}s")
    if "speed_mps" in figs:
        parts.append(f"speed={figs['speed_mps']:.2f}m/s")
    for k in ("segments", "length_m", "rows"):
        if k in figs:
            parts.append(f"{k}={_fmt(figs[k])}")
    return " ".join(parts)


def workspace_report(ws: Workspace, stages: list[tuple[str, str]]) -> dict[str, Any]:
    """Per video: each video stage's status, reason and figures; its clips nested with theirs.
    ``stages``: (name, kind) in pipeline order; counts are per item of that kind."""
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
        v["clips"] = list(v["clips"].values())
        video_stopped = False
        for name, kind in stages:
            items = [v] if kind == "video" else v["clips"]
            for it in items:
                st = it["stages"].get(name)
                if st is None:
                    # an item an earlier stage filtered or failed never reaches this one: not pending
                    stopped = video_stopped or any(x.get("status") in (FILTERED, FAILED) for x in it["stages"].values())
                    st = it["stages"][name] = {"status": UPSTREAM if stopped else PENDING}
                counts.setdefault(name, {}).setdefault(st["status"], 0)
                counts[name][st["status"]] += 1
            if kind == "video" and v["stages"].get(name, {}).get("status") in (FILTERED, FAILED):
                video_stopped = True
    return {"workspace": str(ws.root), "videos": list(videos.values()), "counts": counts}


SYMBOL = {"done": "[green]done[/]", "filtered": "[yellow]filtered[/]", "failed": "[red]FAILED[/]", "pending": "[dim]pending[/]",
          UPSTREAM: "[dim]-[/]"}


def print_report(report: dict[str, Any], stages: list[tuple[str, str]]) -> None:
    """A table: one row per video and per clip, a status per stage, then the latest figures."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if Console().is_terminal else 160)
    table = Table(title=f"workspace {report['workspace']}", show_lines=False)
    table.add_column("video / clip", style="bold", no_wrap=True)
    for name, _ in stages:
        table.add_column(name, no_wrap=True)
    table.add_column("figures")
    notes = []
    for v in report["videos"]:
        rows = [(v["video_id"], v["stages"], "video")] + [(f"  {c['clip_id']}", c["stages"], "clip") for c in v["clips"]]
        for label, sts, kind in rows:
            cells, latest, merged = [], {}, {}
            for name, skind in stages:
                if name not in sts and skind != kind:
                    cells.append("")  # e.g. a video-level stage on a clip row
                    continue
                st = sts.get(name, {"status": PENDING})
                cells.append(SYMBOL.get(st["status"], st["status"]))
                if st["status"] != PENDING:
                    latest = st.get("figures") or {}
                    merged.update(latest)
                if st.get("reason"):
                    notes.append((label.strip(), name, st["status"], st["reason"]))
            figs = clip_figures(merged) if kind == "clip" else " ".join(
                f"{k}={_fmt(latest[k])}" for k in KEY_FIGURES if k in latest)
            table.add_row(label, *cells, figs)
    console.print(table)
    colour = {"filtered": "yellow", "failed": "red"}
    for item, stage, status, reason in notes:
        console.print(f"[{colour.get(status, 'white')}]{item} {stage} {status}:[/] {reason}", highlight=False)
    totals = "; ".join(f"{n}: " + ", ".join(f"{v} {k}" for k, v in sorted(c.items())) for n, c in report["counts"].items())
    console.print(totals, highlight=False)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, int) and v > 10_000:
        return f"{v / 1e6:.1f}MB"
    return str(v)
