"""What a workspace holds and where it goes: ``inspect``, ``report``, ``view``, ``export``,
``rehydrate``, ``evaluate-odometry``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..config import ConfigError
from ..workspace import Workspace, WorkspaceBusy
from .common import WorkspaceOpt, app, check_executor, fail


def _require_workspace(path: Path) -> None:
    """Refuse a folder that no pipeline run wrote (the commands that read a workspace write into it)."""
    if not path.is_dir():
        fail(f"workspace {path} does not exist")
    if not (path / "ledger.sqlite").is_file():
        fail(f"{path} is not a workspace (no ledger.sqlite): give the folder `stereourban run --workspace` wrote")


@app.command("evaluate-odometry")
def evaluate_odometry_cmd(workspace: Path = WorkspaceOpt,
                          gt: Path = typer.Option(..., "--gt", help="Ground truth: DIR/<video_id>.gt/left.tum "
                                                  "(synthetic source), DIR/<clip_id>.tum or DIR/<video_id>.tum"),
                          as_json: bool = typer.Option(False, "--json")) -> None:
    """ATE/RPE of every trajectory against ground truth (evo; SE(3) and Sim(3)), with plots."""
    from ..odometry.evaluate import evaluate_workspace, report_lines

    _require_workspace(workspace)
    report = evaluate_workspace(Workspace(workspace), gt)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
        return
    for line in report_lines(report):
        typer.echo(line)
    if report["without_ground_truth"]:
        typer.echo(f"no ground truth for: {', '.join(report['without_ground_truth'])}", err=True)
    if not report["trajectories"]:
        fail("nothing to evaluate", 1)


EXPORT_FORMATS = ("annotations", "lerobot", "kitti", "opencv", "ros")


@app.command("export")
def export_cmd(workspace: Path = WorkspaceOpt,
               fmt: str = typer.Option(..., "--format", help="annotations (everything but pixels, with a dataset "
                                       "card), lerobot (LeRobot v3.0), kitti, opencv or ros (per trajectory segment)"),
               out: Path = typer.Option(..., "--out", help="Folder to write (annotations and lerobot: replaced whole)"),
               quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars.")) -> None:
    """A workspace in the formats other tools read: an annotations release, LeRobot, KITTI, OpenCV, ROS."""
    from ..export.camera_formats import ExportError, export

    if fmt not in EXPORT_FORMATS:
        fail(f"unknown format {fmt!r} (choose from {', '.join(EXPORT_FORMATS)})")
    _require_workspace(workspace)
    ws = Workspace(workspace)
    try:
        if fmt == "annotations":
            from ..export.annotations import export_annotations

            rel = export_annotations(ws, out, progress=not quiet)
            size = sum(f["bytes"] for f in rel["files"].values())
            typer.echo(f"annotations of {rel['videos']} video(s), {rel['clips']} clip(s), "
                       f"{sum(rel['counts'].values())} rows in {out} ({size / 1e3:.1f} kB)")
        elif fmt == "lerobot":
            from ..export.lerobot import export_lerobot

            info = export_lerobot(ws, out, progress=not quiet)
            typer.echo(f"LeRobot v3.0 dataset: {info['total_episodes']} episode(s), {info['total_frames']} frames "
                       f"at {info['fps']} fps in {out}")
        else:
            written = export(ws, fmt, out)
            typer.echo(f"{len(written)} file(s) in {out}")
    except ExportError as e:
        fail(str(e))


@app.command("rehydrate")
def rehydrate_cmd(annotations: Path = typer.Option(..., "--annotations", help="An annotations release folder"),
                  workspace: Path = WorkspaceOpt, jobs: Optional[int] = typer.Option(None, "--jobs", "-j"),
                  executor: Optional[str] = typer.Option(None, "--executor", help="local or ray"),
                  quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
                  as_json: bool = typer.Option(False, "--json", help="Print the per-video report as JSON.")) -> None:
    """Rebuild a workspace from an annotations release: download each source again, check it is the
    released video, rebuild clips, pairs and shards with the released calibration, poses and labels."""
    from ..export.rehydrate import ReleaseError, rehydrate

    try:
        if executor is not None:
            check_executor(executor, "--executor")
        # jobs: the release's config unless --jobs says otherwise
        report = rehydrate(annotations, workspace, jobs=jobs, progress=not quiet, executor=executor,
                           echo=lambda m: typer.echo(m, err=True))
    except (ReleaseError, ConfigError, WorkspaceBusy) as e:
        fail(str(e))
    bad = {v: r for v, r in report["videos"].items() if r["status"] != "done"}
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        for v, r in report["videos"].items():
            typer.echo(f"{v}: {r['status']}" + (f" at {r['stage']}: {r['reason']}" if r["status"] != "done" else
                                               f" ({len(r['clips'])} clip(s))"))
    if bad:
        typer.echo(f"{len(bad)} of {len(report['videos'])} video(s) not rebuilt as released; see "
                   f"{workspace / 'rehydrate.json'}", err=True)
        raise typer.Exit(1)


@app.command("report")
def report_cmd(workspace: Path = WorkspaceOpt,
               out: Optional[Path] = typer.Option(None, "--out", help="Folder of the site (default W/report)"),
               quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.")) -> None:
    """A static HTML report of the workspace: every video and clip, its decisions, overlay videos and plots."""
    from ..report.site import build_report

    _require_workspace(workspace)
    rep = build_report(Workspace(workspace), out, progress=not quiet)
    typer.echo(f"report: {rep['clips_built']} clip page(s) built, {rep['clips_skipped']} up to date, "
               f"{rep['seconds']:.1f} s: {Path(rep['out']) / 'index.html'}")


@app.command("view")
def view_cmd(workspace: Path = WorkspaceOpt,
             clip: Optional[str] = typer.Option(None, "--clip", help="The clip to record (a clip id of the workspace)"),
             all_clips: bool = typer.Option(False, "--all", help="One recording per clip with odometry"),
             out: Optional[Path] = typer.Option(None, "--out", help="The .rrd file (with --all: its folder; default "
                                                "W/view/<clip_id>.rrd, which the report links)"),
             predictions: Optional[Path] = typer.Option(None, "--predictions", help="`evaluate --predictions` "
                                                        "Parquet: the policy's waypoints beside the labels"),
             quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.")) -> None:
    """A Rerun recording of a clip: images, cameras, trajectory, depth, tracks, labels, predictions, quality."""
    from ..report.view import ViewError, write_all, write_recording

    _require_workspace(workspace)
    if all_clips == bool(clip):
        fail("give one of --clip CLIP or --all")
    ws = Workspace(workspace)
    try:
        if all_clips:
            done = write_all(ws, out, predictions, progress=not quiet)
            for cid, rec in done.items():
                typer.echo(f"{cid}: {rec['error']}" if "error" in rec else
                           f"{cid}: {rec['frames']} frames, {rec['rows']} rows -> {rec['path']}")
            if not done or any("error" in r for r in done.values()):
                fail("some clips have no recording" if done else "no clip has odometry", 1)
        else:
            rec = write_recording(ws, clip, out, predictions)
            predicted = f", {rec['predicted']} predicted" if predictions else ""
            typer.echo(f"{clip}: {rec['frames']} frames ({rec['posed']} posed), {rec['rows']} label rows{predicted} "
                       f"-> {rec['path']} ({rec['bytes'] / 1e6:.1f} MB); open it with `rerun {rec['path']}`")
    except ViewError as e:
        fail(str(e))


@app.command("inspect")
def inspect_cmd(workspace: Optional[Path] = typer.Option(None, "--workspace", "-w", help="A workspace to report on."),
                shards: Optional[Path] = typer.Option(None, "--shards", help="A shard folder: counts, scenario mix "
                                                      "and a contact sheet PNG"),
                sheet: Optional[Path] = typer.Option(None, "--sheet", help="Contact sheet path (default: "
                                                     "SHARDS/../contact_sheet.png)"),
                samples: int = typer.Option(8, "--samples", help="Samples on the contact sheet"),
                as_json: bool = typer.Option(False, "--json", help="One JSON object on stdout.")) -> None:
    """Per video and clip: each stage's status, reason and key figures (or, with --shards, what the shards hold)."""
    if shards is not None:
        from ..dataset.card import write_shards_card
        from ..dataset.report import contact_sheet, print_shards_report, shards_report

        try:
            rep = shards_report(shards)
            rep["card"] = str(write_shards_card(shards))  # README.md: the folder as a Hugging Face dataset
            if sum(rep["rows"].values()):
                rep["contact_sheet"] = str(contact_sheet(shards, sheet or shards.parent / "contact_sheet.png", samples))
        except (FileNotFoundError, ValueError) as e:
            fail(str(e))
        if as_json:
            typer.echo(json.dumps(rep, indent=2))
        else:
            print_shards_report(rep)
            if rep.get("contact_sheet"):
                typer.echo(f"contact sheet: {rep['contact_sheet']}")
            typer.echo(f"dataset card: {rep['card']}")
        return
    if workspace is None:
        fail("give --workspace W (or --shards DIR)")
    from ..report.inspect import print_report, workspace_report
    from ..runner.pipeline import GRAPH

    _require_workspace(workspace)
    report = workspace_report(Workspace(workspace), GRAPH.stages)
    if as_json:
        typer.echo(json.dumps(report, indent=2, default=str))
    else:
        print_report(report, GRAPH.stages)
