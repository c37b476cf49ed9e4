"""Build a manifest from a yt-dlp search, keeping only entries that look like VR180.

The search itself is yt-dlp (``ytsearchN:QUERY``); each hit's full info (formats) is then
fetched without downloading. An entry is kept when its formats say stereo/VR (YouTube's
VR180 formats carry notes like '2160s, mesh'), or its projection field is set, or its title
or description names VR180 / 180 3D. Merging into an existing manifest skips known ids
and URLs.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable

from .manifest import Source, load_manifest, write_manifest

TITLE_HINTS = re.compile(r"vr\s?180|180\s?vr|180\s?°?\s?3d|3d\s?180|stereoscopic|vr180", re.I)
FORMAT_HINTS = re.compile(r"\bmesh\b|\b\d{3,4}s\b|stereo|3d", re.I)


def vr180_evidence(info: dict[str, Any]) -> str | None:
    """Why an info dict looks like VR180 stereo, or None."""
    for f in info.get("formats") or []:
        note = " ".join(str(f.get(k) or "") for k in ("format_note", "format"))
        if FORMAT_HINTS.search(note) and f.get("vcodec") != "none":
            return f"format {f.get('format_id')}: {note.strip()}"
        if f.get("projection"):
            return f"format {f.get('format_id')}: projection {f['projection']}"
    if info.get("projection"):
        return f"projection {info['projection']}"
    text = f"{info.get('title') or ''} {info.get('description') or ''}"
    m = TITLE_HINTS.search(text)
    if m:
        return f"title/description says {m.group(0)!r}"
    return None


def safe_id(info: dict[str, Any]) -> str:
    raw = f"{info.get('extractor_key') or info.get('ie_key') or 'web'}-{info.get('id') or ''}".lower()
    vid = re.sub(r"[^A-Za-z0-9_-]+", "-", raw).strip("-")[:64]
    return vid or "video"


def to_source(info: dict[str, Any]) -> Source:
    url = info.get("webpage_url") or info.get("original_url") or info.get("url") or ""
    caption = (info.get("description") or "").strip().splitlines()
    return Source(video_id=safe_id(info), url=url, title=info.get("title") or "",
                  caption=caption[0][:300] if caption else "", license=info.get("license") or "",
                  city=info.get("location") or "")


def select(infos: Iterable[dict[str, Any]], known: Iterable[Source] = ()) -> tuple[list[Source], list[tuple[str, str]]]:
    """(kept sources, [(id, why skipped)]) from full info dicts; known ids and URLs are skipped."""
    known = list(known)
    ids, urls = {s.video_id for s in known}, {s.url for s in known}
    kept, skipped = [], []
    for info in infos:
        src = to_source(info)
        why = vr180_evidence(info)
        if src.video_id in ids or src.url in urls:
            skipped.append((src.video_id, "already in the manifest"))
        elif why is None:
            skipped.append((src.video_id, "no sign of VR180 (formats, projection, title)"))
        elif not src.url:
            skipped.append((src.video_id, "no URL"))
        else:
            kept.append(src)
            ids.add(src.video_id)
            urls.add(src.url)
    return kept, skipped


def search(query: str, max_results: int, player_clients: list[str] | None = None) -> list[dict[str, Any]]:
    """Full info dicts (with formats) of the first ``max_results`` hits of a YouTube search."""
    import yt_dlp

    opts = {"quiet": True, "no_warnings": True, "skip_download": True, "extract_flat": "in_playlist",
            "extractor_args": {"youtube": {"player_client": player_clients or ["android_vr"]}}}
    with yt_dlp.YoutubeDL(opts) as ydl:
        res = ydl.extract_info(f"ytsearch{max_results}:{query}", download=False) or {}
        infos = []
        for entry in res.get("entries") or []:
            url = entry.get("url") or entry.get("webpage_url")
            if not url:
                continue
            try:
                infos.append(ydl.extract_info(url, download=False, process=False))
            except yt_dlp.utils.DownloadError:
                continue  # private or removed since the search index was built
        return infos


def discover(query: str, max_results: int, out: str | Path) -> tuple[list[Source], list[tuple[str, str]]]:
    out = Path(out)
    known = load_manifest(out) if out.is_file() else []
    kept, skipped = select(search(query, max_results), known)
    if kept or not out.is_file():
        write_manifest(out, known + kept)
    return kept, skipped
