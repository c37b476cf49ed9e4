"""Stage 1, download: fetch each manifest row into ``W/videos/<video_id>/``.

- URLs go through yt-dlp used as a library. The format selector prefers stereo VR180 streams
  (format notes with 'mesh', '3d', 'stereo' or 'vr'), then the highest resolution up to
  ``max_height``, video only unless ``audio``. A partial ``.part`` file from a killed run is
  resumed by yt-dlp (HTTP range requests); the media is moved into place only once yt-dlp
  reports it complete and its size checks out, so a partial file is never trusted.
- Local paths and ``file://`` URLs are hard-linked when possible, else copied; never moved.
- Transient errors (timeouts, 5xx, resets) are retried with exponential back-off; permanent
  ones (404, private, removed, geo-blocked) fail the item at once with yt-dlp's reason.

Outputs: ``source.media`` (the extension is not trusted; probe reads the content),
``info.json`` (yt-dlp's metadata, or one built for local files, plus our manifest row) and
``download.json`` (what was fetched, from where, bytes, format).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from ..config import setting
from ..ledger import Entry
from ..manifest import Source
from ..workspace import Workspace, atomic_path, atomic_write_json, read_json
from .base import ItemFailed, Outcome, Stage, StageContext, Task, show, source_args


@dataclass
class DownloadConfig:
    """yt-dlp options for fetching sources (used as a library, never as a shell command)."""

    max_height: int = setting(2160, at_least=1)  # resolution cap for the video stream
    audio: bool = False  # video only unless asked: the pipeline never uses sound
    player_clients: list[str] = field(default_factory=lambda: ["android_vr"])  # YouTube: stereo VR180 formats
    format: str = ""  # a full yt-dlp format spec overrides the default selection
    # video_id -> yt-dlp format id tried before the default selection (rehydrate: the released ones)
    formats: dict[str, str] = field(default_factory=dict)
    rate_limit: str = ""  # e.g. "5M" (bytes/s); empty = unlimited
    cookies_file: str = ""  # a Netscape cookies file for yt-dlp (private or age-gated videos)
    proxy: str = ""  # an http(s) or socks proxy URL for yt-dlp
    retries: int = setting(3, at_least=1)  # attempts for transient errors (network, 5xx)
    backoff_s: float = setting(2.0, at_least=0)  # first retry delay, doubled each time
    socket_timeout_s: float = setting(30.0, above=0)  # a stalled connection fails after this
    link_local: bool = True  # hard-link local files when possible, else copy; never move

STEREO_HINTS = re.compile(r"mesh|3d|stereo|\bvr\b|vr180|\d+s\b", re.I)
PERMANENT = re.compile(
    r"HTTP Error (400|401|403|404|410|451)|private video|video unavailable|has been removed|"
    r"not available in your country|geo.?restrict|copyright|account.*terminated|unsupported url|"
    r"no video formats|requested format is not available|sign in to confirm your age|members.only", re.I)


def _complete(task: Task, ws: Workspace, entry: Entry) -> bool:
    """Done, and still the manifest's source (the outputs record checks the files)."""
    rec = ws.download_record(task.video_id)
    if not rec.is_file():
        return False
    done = read_json(rec)
    # a changed URL in the manifest means a different source: fetch again
    if done.get("url") != task.args["source"]["url"]:
        return False
    # a local file that changed since (re-exported, re-rendered) is taken again
    local = Source.from_row(task.args["source"]).local_path
    return local is None or _stamp(local) == done.get("source_stamp")


def _stamp(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def format_selector(cfg: DownloadConfig, prefer: str = ""):
    """A yt-dlp format selector (callable form): the ``prefer`` format id when the site still offers
    it, else stereo first, then resolution, then bitrate."""

    def select(ctx: dict[str, Any]):
        formats = ctx.get("formats") or []
        same = [f for f in formats if prefer and str(f.get("format_id")) == prefer]
        if same:
            yield same[0]
            return
        # vcodec None means unknown (e.g. a direct file link), 'none' means audio only
        videos = [f for f in formats if f.get("vcodec") != "none" and (f.get("height") or 0) <= cfg.max_height]
        if not videos:
            return
        def key(f: dict) -> tuple:
            note = " ".join(str(f.get(k) or "") for k in ("format_note", "format", "format_id"))
            stereo = bool(STEREO_HINTS.search(note)) or f.get("projection") in ("mesh", "equirectangular")
            video_only = f.get("acodec") in (None, "none")
            return (stereo, f.get("height") or 0, video_only != cfg.audio, f.get("tbr") or 0)
        best = max(videos, key=key)
        if cfg.audio and best.get("acodec") in (None, "none"):
            audios = [f for f in formats if f.get("acodec") not in (None, "none") and f.get("vcodec") == "none"]
            if audios:
                audio = max(audios, key=lambda f: f.get("abr") or 0)
                yield {"format_id": f"{best['format_id']}+{audio['format_id']}", "requested_formats": [best, audio],
                       "ext": best.get("ext", "mp4"), "protocol": f"{best.get('protocol')}+{audio.get('protocol')}",
                       "vcodec": best.get("vcodec"), "acodec": audio.get("acodec"),
                       "width": best.get("width"), "height": best.get("height")}
                return
        yield best

    return select


class _QuietLogger:
    """yt-dlp prints errors to stderr even when quiet; we report them through the ledger."""

    def debug(self, msg: str) -> None:
        pass

    info = warning = error = debug


def ydl_options(cfg: DownloadConfig, staging: Path, hooks: list, video_id: str = "") -> dict[str, Any]:
    opts: dict[str, Any] = {
        "format": cfg.format or format_selector(cfg, cfg.formats.get(video_id, "")),
        "outtmpl": {"default": str(staging / "media.%(ext)s")},
        "continuedl": True,  # resume .part files
        "retries": 1,  # our own loop does back-off across attempts
        "fragment_retries": 3,
        "socket_timeout": cfg.socket_timeout_s,
        "noplaylist": True,
        "quiet": True,
        "no_warnings": True,
        "noprogress": True,
        "progress_hooks": hooks,
        "logger": _QuietLogger(),
        "enable_file_urls": True,
        "extractor_args": {"youtube": {"player_client": list(cfg.player_clients)}} if cfg.player_clients else {},
        "overwrites": False,
    }
    if cfg.rate_limit:
        from yt_dlp.utils import parse_bytes

        rate = parse_bytes(cfg.rate_limit)
        if rate is None:
            raise ItemFailed(f"download.rate_limit {cfg.rate_limit!r} is not a byte rate like '5M'")
        opts["ratelimit"] = rate
    if cfg.cookies_file:
        opts["cookiefile"] = cfg.cookies_file
    if cfg.proxy:
        opts["proxy"] = cfg.proxy
    return opts


class _Progress:
    """A tqdm bar per download, fed by yt-dlp's progress hook."""

    def __init__(self, name: str, enabled: bool):
        self.name, self.enabled, self.bar, self.finished = name, enabled, None, None

    def __call__(self, d: dict[str, Any]) -> None:
        if d.get("status") == "finished":
            self.finished = d
        if not self.enabled:
            return
        from tqdm import tqdm

        total = d.get("total_bytes") or d.get("total_bytes_estimate")
        if self.bar is None:
            self.bar = tqdm(total=total, desc=f"  {self.name}", unit="B", unit_scale=True, leave=False,
                            file=sys.stderr, initial=d.get("downloaded_bytes") or 0)
        if total and self.bar.total != total:
            self.bar.total = total
        self.bar.n = d.get("downloaded_bytes") or self.bar.n
        self.bar.refresh()
        if d.get("status") in ("finished", "error"):
            self.bar.close()


def _fetch_url(src: Source, cfg: DownloadConfig, ws: Workspace, progress: bool) -> dict[str, Any]:
    import yt_dlp

    staging = ws.download_staging(src.video_id)  # survives a killed run so that yt-dlp can resume
    staging.mkdir(parents=True, exist_ok=True)
    delay = cfg.backoff_s
    last = ""
    for attempt in range(1, max(1, cfg.retries) + 1):
        hook = _Progress(src.video_id, progress)
        try:
            with yt_dlp.YoutubeDL(ydl_options(cfg, staging, [hook], src.video_id)) as ydl:
                info = ydl.extract_info(src.url, download=True)
                info = ydl.sanitize_info(info)
            break
        except yt_dlp.utils.DownloadError as e:
            last = _clean(str(e))
            if PERMANENT.search(last) or attempt == cfg.retries:
                raise ItemFailed(f"yt-dlp: {last}", {"attempts": attempt}) from None
            time.sleep(delay)
            delay *= 2
    else:  # pragma: no cover - the loop always breaks or raises
        raise ItemFailed(f"yt-dlp: {last}")
    if info.get("_type") == "playlist":
        raise ItemFailed("URL is a playlist or channel; list its videos as separate manifest rows")
    files = [p for p in staging.iterdir() if p.is_file() and not p.name.endswith((".part", ".ytdl")) and p.name.startswith("media.")]
    if len(files) != 1:
        raise ItemFailed(f"yt-dlp reported success but left {len(files)} media files in {staging}")
    media = files[0]
    expected = info.get("filesize") or (hook.finished or {}).get("total_bytes")
    size = media.stat().st_size
    if expected and size != expected:
        raise ItemFailed(f"downloaded {size} bytes but the server announced {expected}: incomplete, will retry")
    os.replace(media, ws.media_path(src.video_id))
    shutil.rmtree(staging, ignore_errors=True)
    return {"info": info, "bytes": size, "format_id": info.get("format_id"), "ext": info.get("ext"),
            "attempts": attempt}


def _clean(msg: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", msg).replace("ERROR: ", "").strip()


def _take_local(src: Source, cfg: DownloadConfig, ws: Workspace) -> dict[str, Any]:
    path = src.local_path
    if path is None or not path.exists():
        raise ItemFailed(f"local file not found: {path}")
    if not path.is_file():
        raise ItemFailed(f"not a regular file: {path}")
    if not os.access(path, os.R_OK):
        raise ItemFailed(f"local file is not readable: {path}")
    dest = ws.media_path(src.video_id)
    dest.parent.mkdir(parents=True, exist_ok=True)
    how = "copy"
    with atomic_path(dest) as tmp:
        linked = False
        if cfg.link_local:
            try:
                tmp.unlink()
                os.link(path, tmp)
                linked, how = True, "hardlink"
            except OSError:
                pass
        if not linked:
            shutil.copyfile(path, tmp)
    info = {"id": src.video_id, "title": src.title or path.stem, "description": src.caption,
            "uploader": "", "license": src.license, "chapters": [], "webpage_url": src.url,
            "extractor": "local", "ext": path.suffix.lstrip(".")}
    return {"info": info, "bytes": path.stat().st_size, "format_id": "local", "ext": path.suffix.lstrip("."),
            "how": how, "attempts": 1, "source_stamp": _stamp(path)}


def run(task: Task, ctx: StageContext) -> Outcome:
    src = Source.from_row(task.args["source"])
    cfg = ctx.config.download
    ws = ctx.workspace
    t0 = time.time()
    got = _take_local(src, cfg, ws) if src.local_path is not None else _fetch_url(src, cfg, ws, ctx.config.executor.progress)
    info = dict(got.pop("info"))
    info["stereourban"] = {"manifest": src.to_row()}
    atomic_write_json(ws.info_path(src.video_id), info)
    figures = {"bytes": got["bytes"], "seconds": round(time.time() - t0, 3), "format_id": got["format_id"],
               "attempts": got["attempts"], "title": info.get("title", "")}
    if info.get("duration"):
        figures["duration_s"] = info["duration"]
    if "how" in got:
        figures["how"] = got["how"]
    atomic_write_json(ws.download_record(src.video_id),
                      {"url": src.url, "source_stamp": got.get("source_stamp"), **figures})
    return Outcome(figures=figures, outputs=[ws.media_path(src.video_id), ws.info_path(src.video_id),
                                             ws.download_record(src.video_id)])


STAGE = Stage("download", "video", run, help="Fetch every manifest row (yt-dlp for URLs; local files hard-linked or copied).",
              outputs="videos/<video_id>/source.media, info.json, download.json", args=source_args,
              complete=_complete, settings=DownloadConfig,
              summary=partial(show, ("bytes", "duration_s", "how")))
