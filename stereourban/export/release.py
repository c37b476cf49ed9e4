"""What an annotations release is (``export --format annotations`` writes it, ``rehydrate`` reads it).

The release's tables are documented in ``export/annotations.py``. Here: its columns, the check that
a release folder is whole (every file's size and sha256 against ``release.json``), and the one
rule of rehydration: a rebuilt row takes its label columns from the release, so that the labels
users train on are the published ones, byte for byte.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ..dataset.schema import COLUMNS
from ..workspace import file_sha256

RELEASE_VERSION = 1
RELEASE = "release.json"
PIXEL_COLUMNS = ("left_jpeg", "right_jpeg", "context_jpeg", "depth_png", "depth_size", "tracks_xy", "tracks_vis")
LABEL_COLUMNS = tuple(c.name for c in COLUMNS if c.name not in PIXEL_COLUMNS)  # ``split`` included
TABLES = ("sources", "clips", "frames", "poses", "quality", "windows")


class ReleaseError(ValueError):
    """A release folder that is incomplete, damaged or of another version; names the file."""


@dataclass
class Release:
    root: Path
    meta: dict[str, Any]

    def table(self, name: str) -> list[dict[str, Any]]:
        return pq.read_table(self.root / f"{name}.parquet").to_pylist()

    def rows(self) -> list[dict[str, Any]]:
        out = []
        for rel in sorted(f for f in self.meta["files"] if f.startswith("rows/")):
            out += pq.read_table(self.root / rel).to_pylist()
        return out

    @property
    def config_text(self) -> str:
        p = self.root / "config.toml"
        return p.read_text() if p.is_file() else ""


def load_release(root: str | Path) -> Release:
    """The release in ``root`` after checking every file ``release.json`` lists (size, then sha256)."""
    root = Path(root)
    idx = root / RELEASE
    if not idx.is_file():
        raise ReleaseError(f"{root}: no {RELEASE}: not an annotations release (make one with "
                           "`stereourban export --format annotations`)")
    try:
        meta = json.loads(idx.read_text())
    except json.JSONDecodeError as e:
        raise ReleaseError(f"{idx}: not valid JSON ({e})") from None
    if meta.get("release_version") != RELEASE_VERSION:
        raise ReleaseError(f"{idx}: release version {meta.get('release_version')!r}, this stereourban reads "
                           f"version {RELEASE_VERSION}")
    for name in [f"{t}.parquet" for t in TABLES]:
        if name not in meta.get("files", {}):
            raise ReleaseError(f"{idx}: lists no {name}")
    for rel, rec in meta["files"].items():
        p = root / rel
        if not p.is_file():
            raise ReleaseError(f"{p}: missing from the release ({RELEASE} lists it)")
        if p.stat().st_size != rec["bytes"] or file_sha256(p) != rec["sha256"]:
            raise ReleaseError(f"{p}: damaged: its size or sha256 differs from {RELEASE}'s (download the release again)")
    return Release(root, meta)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return False
        if a and isinstance(a[0], str):
            return list(a) == list(b)
        x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return bool(np.all((np.float32(x) == np.float32(y)) | (np.isnan(x) & np.isnan(y))))
    if isinstance(a, float) or isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or np.float32(a) == np.float32(b)
    return a == b


def apply_labels(rows: list[dict[str, Any]], released: list[dict[str, Any]], where: str) -> int:
    """Give each rebuilt row the release's label columns; returns how many rows the rebuild had
    computed differently (0 when the release's poses and calibration reproduce its labels).
    Raises ReleaseError when the rebuild made other rows than the release holds."""
    by_key = {(r["clip_id"], int(r["frame_index"])): r for r in released}
    keys = [(r["clip_id"], int(r["frame_index"])) for r in rows]
    extra, gone = sorted(set(keys) - set(by_key)), sorted(set(by_key) - set(keys))
    if extra or gone:
        raise ReleaseError(f"{where}: the rebuild labels other frames than the release "
                           f"({len(gone)} released rows not rebuilt, e.g. {gone[:3]}; {len(extra)} new, e.g. {extra[:3]})")
    cols = [c for c in LABEL_COLUMNS if c in rows[0]] if rows else []
    differ = 0
    for row, key in zip(rows, keys):
        rel = by_key[key]
        differ += any(not _same(row[c], rel[c]) for c in cols)
        row.update({c: rel[c] for c in cols})
    return differ


CLIP_FILE_RE = r"{clip}(\.[0-9]{{1,4}})?\.tum"


def check_names(rel: "Release") -> None:
    """Every id and file name the release would make rehydrate write, checked against the
    manifest's rules before anything is written; ReleaseError listing each problem."""
    from ..manifest import VIDEO_ID_RE

    problems: list[str] = []
    videos = set()
    for s in rel.table("sources"):
        vid = str(s.get("video_id", ""))
        if not VIDEO_ID_RE.match(vid):
            problems.append(f"sources.parquet: video_id {vid!r} is not 1-64 letters, digits, '-' or '_'")
            continue
        try:
            row = json.loads(s.get("manifest_json") or "{}") or {}
        except json.JSONDecodeError:
            row = {"video_id": "(manifest_json does not parse)"}
        if row and row.get("video_id") != vid:
            problems.append(f"sources.parquet: video {vid!r} carries a manifest row for {row.get('video_id')!r}")
        videos.add(vid)
    clips = set()
    for c in rel.table("clips"):
        cid, vid = str(c.get("clip_id", "")), str(c.get("video_id", ""))
        if vid not in videos:
            problems.append(f"clips.parquet: clip {cid!r} belongs to {vid!r}, which sources.parquet does not list")
        elif not re.fullmatch(re.escape(vid) + r"-c[0-9]{3}", cid):
            problems.append(f"clips.parquet: clip id {cid!r} is not {vid}-cNNN")
        else:
            clips.add(cid)
    for table in ("frames", "poses", "quality", "windows"):
        bad = sorted({str(r.get("clip_id")) for r in rel.table(table)} - clips)
        if bad:
            problems.append(f"{table}.parquet: rows for clips no valid clip row names: {bad[:5]}")
    names = {(str(r.get("clip_id")), str(r.get("file"))) for r in rel.table("poses")}
    for cid, name in sorted(names):
        if not re.fullmatch(CLIP_FILE_RE.format(clip=re.escape(cid)), name):
            problems.append(f"poses.parquet: trajectory file {name!r} of {cid} is not {cid}.tum or {cid}.K.tum")
    bad_rows = sorted({str(r.get("clip_id")) for r in rel.rows()} - clips)
    if bad_rows:
        problems.append(f"rows/: label rows for clips no valid clip row names: {bad_rows[:5]}")
    if problems:
        raise ReleaseError(f"{rel.root}: {len(problems)} problem(s), nothing written:\n  " + "\n  ".join(problems))


def fingerprint(gray) -> str:
    """A 64-bit difference hash of an image (hex): survives re-encoding, not another picture."""
    import cv2

    small = cv2.resize(gray, (9, 8), interpolation=cv2.INTER_AREA).astype(int)
    bits = (small[:, 1:] > small[:, :-1]).ravel()
    return f"{int(''.join('1' if b else '0' for b in bits), 2):016x}"


def hamming(a: str, b: str) -> int:
    return bin(int(a, 16) ^ int(b, 16)).count("1")


def source_fingerprints(media: Path, duration_s: float, count: int = 3) -> dict[str, str]:
    """{time in seconds: fingerprint} of ``count`` frames spread over a source video (the whole
    frame, both eyes, in grey): what rehydrate's ``verify`` compares a re-downloaded source with."""
    import av
    import cv2

    from ..video.probe import decode_at

    out = {}
    with av.open(str(media)) as c:
        vs = c.streams.video[0]
        for k in range(count):
            t = round(duration_s * (k + 1) / (count + 1), 3)
            img = decode_at(c, vs, t, 1.0)
            if img is not None:
                out[f"{t:.3f}"] = fingerprint(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    return out
