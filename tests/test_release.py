"""Release and exchange: an annotations-only release rebuilt through yt-dlp from a loopback server,
the LeRobot export read by lerobot itself, the shard folder read by Hugging Face datasets."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from stereourban.cli import app
from stereourban.export.annotations import export_annotations
from stereourban.export.camera_formats import ExportError
from stereourban.export.lerobot import export_lerobot
from stereourban.geometry.poses import read_tum, read_tum_rows
from stereourban.manifest import Source
from stereourban.export.rehydrate import rehydrate
from stereourban.export.release import LABEL_COLUMNS, ReleaseError
from stereourban.synth.encode import SourceWriter
from stereourban.video import spherical
from stereourban.workspace import Workspace, file_sha256

HERE = Path(__file__).parent
VIDEOS = ("walk", "walk2")


def _sources(url: str) -> list[Source]:
    return [Source(v, f"{url}/{v}.mp4", title=f"a walk ({v})", license="CC-BY-4.0") for v in VIDEOS]


def _labels(shards: Path) -> pa.Table:
    t = pa.concat_tables([pq.read_table(f, columns=list(LABEL_COLUMNS)) for f in sorted(shards.glob("*.parquet"))])
    return t.sort_by([("clip_id", "ascending"), ("timestamp_s", "ascending")])


def _ipc(t: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, t.schema) as w:
        w.write_table(t.combine_chunks())
    return sink.getvalue().to_pybytes()


def test_the_release_holds_everything_but_pixels_and_is_small(built):
    rel, ws = built["rel"], built["ws"]
    meta = json.loads((rel / "release.json").read_text())
    rows = pq.read_table(rel / "rows" / "train-00000.parquet")
    assert set(rows.column_names) == set(LABEL_COLUMNS) and "left_jpeg" not in rows.column_names
    assert meta["counts"] == {"train": rows.num_rows, "test": pq.read_metadata(rel / "rows" / "test-00000.parquet").num_rows}
    src = {r["video_id"]: r for r in pq.read_table(rel / "sources.parquet").to_pylist()}
    assert src["walk"]["sha256"] == file_sha256(ws.media_path("walk")) and src["walk"]["license"] == "CC-BY-4.0"
    assert src["walk"]["url"].startswith("http://127.0.0.1") and src["walk"]["format_id"]
    assert (src["walk"]["width"], src["walk"]["height"]) == (1920, 960) and src["walk"]["fps"] == 10.0
    clips = {r["clip_id"]: r for r in pq.read_table(rel / "clips.parquet").to_pylist()}
    cal = json.loads((ws.clip_dir("walk-c000") / "calib.json").read_text())
    assert clips["walk-c000"]["K"] == cal["K"] and clips["walk-c000"]["R_right_in_left"] == np.ravel(cal["R_right_in_left"]).tolist()
    assert clips["walk-c000"]["kept_spans"]  # the filter's decision travels
    poses = [r for r in pq.read_table(rel / "poses.parquet").to_pylist() if r["clip_id"] == "walk-c000"]
    tum = read_tum_rows(ws.trajectories("walk-c000")[0])
    assert np.array_equal([[r[k] for k in ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")] for r in poses], tum)
    header = yaml.safe_load((rel / "README.md").read_text().split("---\n")[1])
    assert header["license"] == "cc-by-4.0"
    rows_cfg = next(c for c in header["configs"] if c["config_name"] == "rows")
    assert {d["split"] for d in rows_cfg["data_files"]} == {"train", "test"}
    per_clip = sum(f["bytes"] for f in meta["files"].values()) / meta["clips"]
    assert per_clip < 64_000, per_clip  # kilobytes a clip, not megabytes
    print(f"release: {per_clip / 1e3:.1f} kB per 6 s clip")


def _resign(rel: Path) -> None:
    """Sign a changed release again (what a hostile or careless publisher would ship)."""
    meta = json.loads((rel / "release.json").read_text())
    meta["files"] = {n: {"bytes": (rel / n).stat().st_size, "sha256": file_sha256(rel / n)} for n in meta["files"]}
    (rel / "release.json").write_text(json.dumps(meta, indent=2))


def _edit_table(path: Path, column: str, row: int, value) -> None:
    t = pq.read_table(path)
    vals = t[column].to_pylist()
    vals[row] = value
    pq.write_table(t.set_column(t.schema.get_field_index(column), column, pa.array(vals, t[column].type)), path)


def test_rehydrate_through_yt_dlp_gives_the_released_labels_and_counts_what_it_rebuilt_differently(built, tmp_path):
    rel = tmp_path / "rel"  # one released label changed (and signed again): the rebuild must notice it
    shutil.copytree(built["rel"], rel)
    test_rows = rel / "rows" / "test-00000.parquet"
    xy = pq.read_table(test_rows)["future_xy"].to_pylist()
    _edit_table(test_rows, "future_xy", 0, [v + 0.5 for v in xy[0]])
    _resign(rel)
    ws2 = Workspace(tmp_path / "ws2")
    msgs = []
    report = rehydrate(rel, ws2.root, jobs=1, progress=False, echo=msgs.append)
    videos = report["videos"]
    assert videos["walk"]["status"] == "done" and videos["walk2"]["status"] == "differs", videos
    counts = {c: r["labels_recomputed_differently"] for v in videos.values() for c, r in v["clips"].items()}
    assert counts == {"walk-c000": 0, "walk2-c000": 1}  # the released poses reproduce every other label
    assert any(m.startswith("  differs walk2-c000: 1 of ") for m in msgs)
    a = _labels(ws2.shards_dir())
    rel_rows = pa.concat_tables([pq.read_table(f) for f in sorted((rel / "rows").glob("*.parquet"))])
    assert _ipc(rel_rows.sort_by([("clip_id", "ascending"), ("timestamp_s", "ascending")]).select(a.column_names)) == _ipc(a)
    for tum in built["ws"].trajectories("walk-c000"):  # trajectories restored byte for byte
        assert (ws2.odometry_dir() / tum.name).read_bytes() == tum.read_bytes()
    # the images are those of a build from the same file (JPEG noise at most)
    ia = pq.read_table(next(built["ws"].shards_dir().glob("train-*.parquet")), columns=["left_jpeg"])["left_jpeg"]
    ib = pq.read_table(next(ws2.shards_dir().glob("train-*.parquet")), columns=["left_jpeg"])["left_jpeg"]
    for x, y in zip(ia.to_pylist()[::5], ib.to_pylist()[::5]):
        da, db = (cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float) for j in (x, y))
        assert np.abs(da - db).mean() < 1.0
    dl = json.loads(ws2.download_record("walk").read_text())
    assert dl["url"].startswith("http://127.0.0.1")  # fetched again, through yt-dlp


def _reencoded(src: Path, dst: Path, change) -> None:
    """``src`` re-encoded with ``change`` applied to every frame, with its spherical metadata
    (a changed upload)."""
    import av

    info = spherical.read(src)
    with av.open(str(src)) as c:
        s = c.streams.video[0]
        w = None
        for f in c.decode(s):
            img = np.ascontiguousarray(change(f.to_ndarray(format="rgb24")))
            w = w or SourceWriter(dst, img.shape[1], img.shape[0], float(s.average_rate))
            w.write(img)
    w.close(info.stereo)
    spherical.inject(dst, info.stereo, info.bounds)


def test_a_changed_or_vanished_source_is_reported_and_the_others_are_rebuilt(built, tmp_path):
    www = built["www"]
    keep = tmp_path / "walk.orig.mp4"
    shutil.move(www / "walk.mp4", keep)
    try:
        _reencoded(keep, www / "walk.mp4", lambda img: cv2.resize(img, None, fx=0.75, fy=0.75,
                                                                  interpolation=cv2.INTER_AREA))
        res = CliRunner().invoke(app, ["rehydrate", "--annotations", str(built["rel"]), "--workspace",
                                       str(tmp_path / "changed"), "--quiet"])
        assert res.exit_code == 1, res.output
        rep = json.loads((tmp_path / "changed" / "rehydrate.json").read_text())["videos"]
        assert rep["walk"]["stage"] == "verify" and "resolution 1440x720, released 1920x960" in rep["walk"]["reason"]
        assert rep["walk2"]["status"] == "done"  # the other video went on
        assert not (tmp_path / "changed" / "clips" / "walk-c000").exists()
        rows = _labels(Workspace(tmp_path / "changed").shards_dir())
        assert set(rows["video_id"].to_pylist()) == {"walk2"}
        (www / "walk.mp4").unlink()  # gone: the server answers 404
        rep = rehydrate(built["rel"], tmp_path / "gone", progress=False, echo=lambda m: None)["videos"]
        assert rep["walk"]["stage"] == "download" and "404" in rep["walk"]["reason"]
        assert rep["walk2"]["status"] == "done"
    finally:
        (www / "walk.mp4").unlink(missing_ok=True)
        shutil.move(keep, www / "walk.mp4")


def test_a_same_size_source_with_other_pictures_is_caught_by_the_frame_fingerprints(built, tmp_path):
    www = built["www"]
    keep = tmp_path / "walk.orig.mp4"
    shutil.move(www / "walk.mp4", keep)
    try:
        _reencoded(keep, www / "walk.mp4", lambda img: img[::-1])  # upside down: the same size, other pictures
        rep = rehydrate(built["rel"], tmp_path / "flipped", progress=False, echo=lambda m: None)["videos"]
    finally:
        (www / "walk.mp4").unlink(missing_ok=True)
        shutil.move(keep, www / "walk.mp4")
    assert rep["walk"]["stage"] == "verify" and "the pictures differ (the frame at 1.500 s: " in rep["walk"]["reason"], rep
    assert rep["walk2"]["status"] == "done"


def test_a_hostile_release_writes_nothing_and_names_every_problem(built, tmp_path):
    rel = tmp_path / "rel"
    shutil.copytree(built["rel"], rel)
    _edit_table(rel / "poses.parquet", "file", 0, "../../escaped.tum")
    n = pq.read_table(rel / "poses.parquet").num_rows
    _edit_table(rel / "poses.parquet", "file", n - 1, str(tmp_path / "absolute.tum"))
    _edit_table(rel / "clips.parquet", "clip_id", 0, "walk-c000/../../x")
    _edit_table(rel / "sources.parquet", "video_id", 1, "../walk2")
    _resign(rel)
    with pytest.raises(ReleaseError) as e:
        rehydrate(rel, tmp_path / "inside" / "ws", progress=False, echo=lambda m: None)
    msg = str(e.value)
    assert "nothing written" in msg
    for said in ("video_id '../walk2' is not 1-64 letters", "clip id 'walk-c000/../../x' is not walk-cNNN",
                 "clip 'walk2-c000' belongs to 'walk2', which sources.parquet does not list",
                 "trajectory file '../../escaped.tum'", "absolute.tum"):
        assert said in msg or said.replace("'", '"') in msg, (said, msg)
    assert not (tmp_path / "inside").exists() and not list(tmp_path.rglob("escaped.tum"))
    assert not (tmp_path / "absolute.tum").exists()


def test_a_damaged_release_is_refused_before_anything_is_written(built, tmp_path):
    rel = tmp_path / "rel"
    shutil.copytree(built["rel"], rel)
    data = bytearray((rel / "poses.parquet").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (rel / "poses.parquet").write_bytes(bytes(data))
    with pytest.raises(ReleaseError, match=r"poses\.parquet: damaged"):
        rehydrate(rel, tmp_path / "ws", progress=False, echo=lambda m: None)
    assert not (tmp_path / "ws" / "ledger.sqlite").exists()
    shutil.copyfile(built["rel"] / "poses.parquet", rel / "poses.parquet")
    (rel / "rows" / "test-00000.parquet").unlink()
    res = CliRunner().invoke(app, ["rehydrate", "--annotations", str(rel), "--workspace", str(tmp_path / "ws")])
    assert res.exit_code == 2 and "test-00000.parquet: missing" in res.output


def test_a_black_span_and_blurred_frames_go_through_every_export_format(built, tmp_path):
    import av

    from stereourban.clips import RectifiedClip
    from stereourban.runner.executor import run_stage
    from stereourban.export.camera_formats import export
    from stereourban.stages import odometry, shard
    from stereourban.stages.base import StageContext
    from stereourban.stages.rectify import RectifyConfig, clip_writer

    shutil.copytree(built["ws"].root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    clip = RectifiedClip(ws.clip_dir("walk-c000"))
    frames = [f.to_ndarray(format="rgb24") for f in av.open(str(clip.video)).decode(video=0)]
    for i in range(50, 55):
        frames[i] = np.zeros_like(frames[i])  # the lens covered for half a second
    for i in (20, 21):
        frames[i] = cv2.GaussianBlur(frames[i], (0, 0), 6.0)  # two frames too blurred to track
    tmp = clip.root / "damaged"
    tmp.mkdir()
    with clip_writer(tmp, RectifyConfig(), frames[0].shape[1], frames[0].shape[0]) as w:
        for f in frames:
            w.write(f)
    shutil.move(RectifiedClip(tmp).video, clip.video)
    tmp.rmdir()
    ctx = StageContext(ws, built["ctx"].config, force=True)
    for st in (odometry.STAGE, shard.STAGE):
        assert run_stage(st, _sources(built["srv"].url), ctx, progress=False).failed == 0
    events = (ws.odometry_dir() / "walk-c000.quality.csv").read_text()
    assert "black frame at" in events and "blurred" in events
    rel = tmp_path / "rel"
    export_annotations(ws, rel)
    q = pq.read_table(rel / "quality.parquet")
    assert q.schema.field("event").type == pa.string()
    ev = [e for e in q["event"].to_pylist() if e]
    assert any(e.startswith("black frame at") for e in ev) and any(e.startswith("blurred") for e in ev)
    assert export_lerobot(ws, tmp_path / "lerobot")["total_episodes"] >= 2
    for fmt in ("kitti", "opencv", "ros"):
        assert export(ws, fmt, tmp_path / fmt), fmt
    # and into its Rerun recording: the stop at the black span with its reason, the frames no kept
    # segment placed among the unposed ones, every frame once
    from stereourban.report.view import read_recording, telemetry_off, write_recording

    telemetry_off()
    counts = write_recording(ws, "walk-c000")
    rec = read_recording(counts["path"])
    quality = list(csv.DictReader((ws.odometry_dir() / "walk-c000.quality.csv").open()))
    posed = sum(len(read_tum(p)[0]) for p in ws.trajectories("walk-c000"))
    assert counts["frames"] == len(quality) and counts["posed"] == posed
    assert counts["frames"] - posed == len(rec["/unposed/left"]["EncodedImage:blob"]) >= 5  # the black span at least
    stops = [lab for (lab,) in rec["/world/segment-1/stops"]["Points3D:labels"]]
    assert any(s.startswith("black frame at") for s in stops), stops
    assert any(t.startswith("2.00 s: blurred") for (t,) in rec["/events"]["TextLog:text"])


def test_exports_of_a_workspace_without_shards_say_what_to_run(tmp_path):
    for fn in (export_annotations, export_lerobot):
        with pytest.raises(ExportError, match="run `stereourban shard"):
            fn(Workspace(tmp_path / "empty"), tmp_path / "out")


def test_lerobot_reads_the_export_with_the_shard_values(built, tmp_path):
    out = tmp_path / "lerobot"
    info = export_lerobot(built["ws"], out)
    shards = pa.concat_tables([pq.read_table(f) for f in sorted(built["ws"].shards_dir().glob("*.parquet"))])
    assert info["total_frames"] == shards.num_rows and info["fps"] == 2
    probe = [0, 3, info["total_frames"] - 1]
    res = subprocess.run([sys.executable, str(HERE / "lerobot_read.py"), str(out), *map(str, probe)],
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(HERE.parent)))
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout)
    assert got["num_frames"] == shards.num_rows and got["num_episodes"] == info["total_episodes"]
    assert got["features"]["observation.images.left"] == [480, 640, 3] and got["features"]["action"] == [10]
    ep = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    rows = shards.to_pylist()
    by_key = {(r["clip_id"], r["frame_index"]): r for r in rows}
    for idx, item in zip(probe, got["items"]):
        e = ep[item["episode_index"]]
        row = by_key[(e["clip_id"], item["source_frame_index"])]
        assert item["source_timestamp_s"] == row["timestamp_s"]
        assert np.allclose(item["action"], row["future_xy"]) and np.allclose(item["observation.pose"], row["pose"])
        assert np.allclose(item["observation.state"][:3], np.reshape(row["pose"], (4, 4))[:3, 3], atol=1e-5)
        assert item["video_time_error_s"] <= got["tolerance_s"]  # LeRobot's lookup finds the frame
        jpeg = cv2.cvtColor(cv2.imdecode(np.frombuffer(row["left_jpeg"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.abs(np.asarray(item["video_pixels"]) - jpeg[::40, ::40].astype(int)).mean() < 4.0


def test_the_shard_folder_loads_with_hugging_face_datasets(built, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    from datasets import load_dataset

    shards = built["ws"].shards_dir()
    res = CliRunner().invoke(app, ["inspect", "--shards", str(shards), "--sheet", str(tmp_path / "sheet.png")])
    assert res.exit_code == 0, res.output
    assert not (shards / "README.md").exists()  # beside the folder: pandas still reads the folder alone
    header = yaml.safe_load((shards.parent / "README.md").read_text().split("---\n")[1])
    assert header["license"] == "cc-by-4.0" and header["configs"][0]["config_name"] == "default"
    counts = json.loads((shards / "_dataset.json").read_text())["counts"]
    by_card = load_dataset(str(shards.parent), cache_dir=str(tmp_path / "hf"))  # the card's configs
    by_dir = load_dataset("parquet", data_dir=str(shards), cache_dir=str(tmp_path / "hf2"))  # file names
    for ds in (by_card, by_dir):
        assert {k: v.num_rows for k, v in ds.items()} == {"train": counts["train"], "test": counts["test"]}
    row = by_card["test"][0]
    assert row["video_id"] == "walk2" and len(row["future_xy"]) == 10 and isinstance(row["left_jpeg"], bytes)
