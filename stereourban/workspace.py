"""Where every artifact lives in a workspace, and atomic write helpers.

Layout (all names from ``video_id`` / ``clip_id``)::

    W/config.toml                 the resolved config of the last run
    W/manifest.csv                the manifest of the last run
    W/ledger.sqlite               per item and stage: status, figures, error (see ledger.py)
    W/outputs/<stage>/<item>.json what a finished item wrote (files, sizes): decides completeness
    W/videos/<video_id>/          source.media, info.json, download.json, probe.json
    W/clips/<clip_id>/            rectified pairs and their calibration (``ClipFiles``), filter.json, scores/
    W/odometry/<clip_id>[.k].tum  trajectories, <clip_id>.quality.csv (odometry)
    W/samples/<clip_id>.parquet   one clip's rows (shard), packed into
    W/shards/*.parquet            the training samples
    W/logs/<stage>/<item>.log     tracebacks of failed items
    W/.lock                       who holds the workspace now (pid, start time, command)

A file either exists complete or not at all: writers go to a temporary name in the same
folder and ``os.replace`` it into place, so a killed run never leaves a file a re-run trusts.
One command at a time works on a workspace (``Workspace.lock``): an advisory lock the kernel
drops when its process ends, so a killed run's lock is simply taken over.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

TMP_PREFIX = ".tmp-"
_UMASK = os.umask(0)
os.umask(_UMASK)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; on success it is renamed onto ``final``.

    The temporary keeps ``final``'s suffix so that libraries choosing a format by
    extension (PyAV, OpenCV) still work.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=final.suffix, dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are meant to be shared
    try:
        yield tmp_path
        with contextlib.suppress(OSError):
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp_path, final)
        _fsync_dir(final.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success it replaces ``final`` (which may exist)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=TMP_PREFIX + final.name + "-", dir=final.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
        if final.exists():
            old = final.with_name(TMP_PREFIX + "old-" + final.name)
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """The sha256 of a file, read in 4 MiB pieces (sources are GBs)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


class ClipFiles:
    """File names inside ``W/clips/<clip_id>/`` (the folder is written under a temporary name
    and renamed, so writers join these names to whatever folder they are given)."""

    VIDEOS = {"h264": "rectified.mp4", "ffvhuff": "rectified.avi"}  # rectify.codec -> the pairs' video
    FRAMES = "frames.json"
    CALIB = "calib.json"
    PREVIEW = "preview.png"
    ANAGLYPH = "anaglyph.png"
    FILTER = "filter.json"
    SCORES = "scores"  # scores/<scorer>.json

    @staticmethod
    def score(clip_dir: Path, scorer: str) -> Path:
        return Path(clip_dir) / ClipFiles.SCORES / f"{scorer}.json"


class WorkspaceBusy(RuntimeError):
    """Another process holds the workspace; the message names it."""


_HELD: set[str] = set()  # workspace roots this process holds: the lock is re-entrant within a process


class Workspace:
    """Every path of one workspace: stages ask for ``ws.trajectory(clip)``, ``ws.filter_result(clip)``,
    never spell a name. Creating it makes the root folder, nothing else."""

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser().resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

    @contextlib.contextmanager
    def lock(self, command: str = "") -> Iterator[None]:
        """Hold the workspace for this process; WorkspaceBusy at once if another process holds it."""
        key = str(self.root)
        if key in _HELD:  # held by an outer call of this process: it releases the lock
            yield
            return
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            os.close(fd)
            try:
                h = json.loads(holder)
                who = f"pid {h['pid']} since {h['started']} ({h['command']})"
            except (ValueError, KeyError, TypeError):
                who = "another process"
            raise WorkspaceBusy(f"{self.root} is in use by {who}: wait for it to finish or stop it, or use "
                                "another --workspace") from None
        info = {"pid": os.getpid(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                "command": command or " ".join(sys.argv[:3])}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        _HELD.add(key)
        try:
            yield
        finally:
            _HELD.discard(key)
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def relative(self, path: Path) -> str:
        return Path(path).resolve().relative_to(self.root).as_posix()

    # --- fixed files
    @property
    def ledger_path(self) -> Path:
        return self.root / "ledger.sqlite"

    @property
    def config_path(self) -> Path:
        return self.root / "config.toml"

    @property
    def manifest_path(self) -> Path:
        """The manifest of the last command (inspect lists its pending items)."""
        return self.root / "manifest.csv"

    def filter_calibration_path(self) -> Path:
        return self.root / "filter_calibration.json"

    # --- per video
    def video_dir(self, video_id: str) -> Path:
        return self.root / "videos" / video_id

    def media_path(self, video_id: str) -> Path:
        """The fetched media; the extension is not trusted (probe reads the content)."""
        return self.video_dir(video_id) / "source.media"

    def download_staging(self, video_id: str) -> Path:
        """yt-dlp's working folder: survives a killed run so that a download resumes."""
        return self.video_dir(video_id) / "partial"

    def info_path(self, video_id: str) -> Path:
        return self.video_dir(video_id) / "info.json"

    def download_record(self, video_id: str) -> Path:
        return self.video_dir(video_id) / "download.json"

    def probe_path(self, video_id: str) -> Path:
        return self.video_dir(video_id) / "probe.json"

    # --- per clip
    def clip_dir(self, clip_id: str) -> Path:
        return self.root / "clips" / clip_id

    def filter_result(self, clip_id: str) -> Path:
        return self.clip_dir(clip_id) / ClipFiles.FILTER

    def score_path(self, clip_id: str, scorer: str) -> Path:
        return ClipFiles.score(self.clip_dir(clip_id), scorer)

    def odometry_dir(self) -> Path:
        return self.root / "odometry"

    def trajectory(self, clip_id: str, segment: int | None = None) -> Path:
        """``<clip_id>.tum`` (tracked throughout), or segment k's ``<clip_id>.k.tum``."""
        return self.odometry_dir() / (f"{clip_id}.tum" if segment is None else f"{clip_id}.{segment}.tum")

    def trajectories(self, clip_id: str) -> list[Path]:
        """The clip's trajectory files, in segment order."""
        d = self.odometry_dir()
        return sorted(d.glob(f"{clip_id}.tum")) + sorted(d.glob(f"{clip_id}.[0-9]*.tum"),
                                                           key=lambda p: int(p.name.split(".")[-2]))

    def quality_path(self, clip_id: str) -> Path:
        return self.odometry_dir() / f"{clip_id}.quality.csv"

    def rig_path(self, clip_id: str) -> Path:
        """The rig as the odometry refined it from the clip (odometry/rig.py)."""
        return self.odometry_dir() / f"{clip_id}.rig.json"

    def odometry_eval_path(self) -> Path:
        return self.odometry_dir() / "eval.json"

    def part_path(self, clip_id: str) -> Path:
        """The clip's rows before packing (shard stage)."""
        return self.root / "samples" / f"{clip_id}.parquet"

    def shards_dir(self) -> Path:
        return self.root / "shards"

    # --- a rehydrated workspace: what its release says each clip is (rectify and shard follow it)
    def release_dir(self) -> Path:
        return self.root / "release"

    def released_clips(self, video_id: str) -> list[Path]:
        """The release's clip records of a video (``release/clips/<video_id>/<clip_id>.json``), in clip order."""
        return sorted((self.release_dir() / "clips" / video_id).glob("*.json"))

    def released_rows(self, clip_id: str) -> Path:
        return self.release_dir() / "rows" / f"{clip_id}.parquet"

    @property
    def rehydrate_report_path(self) -> Path:
        return self.root / "rehydrate.json"

    def log_path(self, stage: str, item: str) -> Path:
        return self.root / "logs" / stage / f"{item}.log"

    # --- what each finished item wrote (decides completeness; never the ledger's figures)
    def outputs_path(self, stage: str, item: str) -> Path:
        return self.root / "outputs" / stage / f"{item}.json"

    def outputs(self, stage: str, item: str) -> dict[str, dict[str, Any]] | None:
        """The outputs record of a finished item: workspace-relative path -> {bytes[, sha256]}."""
        p = self.outputs_path(stage, item)
        try:
            return read_json(p)["files"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            return None

    def outputs_intact(self, stage: str, item: str) -> bool:
        """Every file the item's outputs record lists exists with its recorded size."""
        files = self.outputs(stage, item)
        if files is None:
            return False
        for rel, rec in files.items():
            p = self.root / rel
            try:
                if p.stat().st_size != rec["bytes"]:
                    return False
            except OSError:
                return False
        return True

    def write_outputs(self, stage: str, item: str, files: dict[str, dict[str, Any]]) -> None:
        atomic_write_json(self.outputs_path(stage, item), {"stage": stage, "item": item, "files": files})

    def clean_temporaries(self) -> int:
        """Remove leftovers of killed writers (never trusted, never read). Returns the count."""
        n = 0
        for p in self.root.rglob(TMP_PREFIX + "*"):
            with contextlib.suppress(OSError):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
                n += 1
        return n
