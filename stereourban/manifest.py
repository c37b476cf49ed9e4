"""Source manifests: CSV or JSONL rows naming the videos to process (../CONTRACT: manifest)."""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from urllib.parse import urlparse

VIDEO_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
LAYOUTS = ("sbs", "tb", "mono", "rl")
PROJECTIONS = ("equirect", "fisheye")
REQUIRED = ("video_id", "url")
OPTIONAL = ("title", "caption", "city", "license", "start_s", "end_s", "baseline_m", "layout", "projection", "fov_deg")


class ManifestError(ValueError):
    """A manifest that cannot be used; the message names the file, row and column."""


@dataclass(frozen=True)
class Source:
    """One manifest row, validated. ``url`` is absolute for local files."""

    video_id: str
    url: str
    title: str = ""
    caption: str = ""
    city: str = ""
    license: str = ""
    start_s: float | None = None
    end_s: float | None = None
    baseline_m: float | None = None
    layout: str | None = None
    projection: str | None = None  # equirect or fisheye: for files without spherical metadata
    fov_deg: float | None = None  # a fisheye's field of view, degrees

    @property
    def local_path(self) -> Path | None:
        """The file for local sources (plain path or file:// URL), else None."""
        if self.url.startswith("file://"):
            return Path(urlparse(self.url).path)
        if "://" in self.url or self.url.startswith(("ytsearch", "ytdl:")):
            return None
        return Path(self.url)

    def to_row(self) -> dict:
        return {k: ("" if v is None else v) for k, v in asdict(self).items()}

    @classmethod
    def from_row(cls, row: dict) -> "Source":
        """Inverse of ``to_row`` (for rows already validated by ``load_manifest``)."""
        def num(v):
            return None if v in ("", None) else float(v)
        return cls(video_id=row["video_id"], url=row["url"], title=row.get("title", ""),
                   caption=row.get("caption", ""), city=row.get("city", ""), license=row.get("license", ""),
                   start_s=num(row.get("start_s")), end_s=num(row.get("end_s")),
                   baseline_m=num(row.get("baseline_m")), layout=row.get("layout") or None,
                   projection=row.get("projection") or None, fov_deg=num(row.get("fov_deg")))


def _float(value: str, where: str, col: str, lo: float = 0.0) -> float | None:
    if value is None or str(value).strip() == "":
        return None
    try:
        x = float(value)
    except ValueError:
        raise ManifestError(f"{where}: column '{col}' must be a number, got {value!r}") from None
    if not math.isfinite(x) or x < lo:
        raise ManifestError(f"{where}: column '{col}' must be a finite number >= {lo}, got {value!r}")
    return x


def _read_rows(path: Path) -> tuple[list[str], list[tuple[int, dict]]]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ManifestError(f"{path}: manifest not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ManifestError(f"{path}: cannot read manifest: {e}") from None
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        rows, cols = [], []
        for n, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise ManifestError(f"{path}:{n}: not valid JSON: {e.msg}") from None
            if not isinstance(obj, dict):
                raise ManifestError(f"{path}:{n}: each line must be a JSON object")
            cols.extend(k for k in obj if k not in cols)
            rows.append((n, {k: ("" if v is None else str(v)) for k, v in obj.items()}))
        return cols, rows
    reader = csv.DictReader(text.splitlines())
    cols = [c.strip() for c in (reader.fieldnames or [])]
    rows = []
    for n, row in enumerate(reader, start=2):  # line 1 is the header
        if None in row:
            raise ManifestError(f"{path}:{n}: more values than header columns")
        rows.append((n, {k.strip(): (v or "").strip() for k, v in row.items()}))
    return cols, rows


def load_manifest(path: str | Path) -> list[Source]:
    """Read and validate a manifest; relative local paths resolve against its folder."""
    path = Path(path)
    cols, rows = _read_rows(path)
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise ManifestError(f"{path}: missing required column(s) {', '.join(missing)} (header: {', '.join(cols) or 'empty'})")
    if not rows:
        raise ManifestError(f"{path}: no rows")
    seen: dict[str, int] = {}
    sources = []
    for n, row in rows:
        where = f"{path}:{n}"
        vid = row.get("video_id", "")
        if not VIDEO_ID_RE.match(vid):
            raise ManifestError(
                f"{where}: video_id {vid!r} is not 1-64 letters, digits, '-' or '_' (no path separators or '..')")
        if vid in seen:
            raise ManifestError(f"{where}: duplicate video_id {vid!r} (first on line {seen[vid]})")
        seen[vid] = n
        url = row.get("url", "")
        if not url:
            raise ManifestError(f"{where}: empty url for {vid!r}")
        if "://" not in url and not url.startswith(("ytsearch", "ytdl:")):
            local = Path(url).expanduser()
            url = str(local if local.is_absolute() else (path.parent / local).resolve())
        layout = row.get("layout", "") or None
        if layout is not None and layout not in LAYOUTS:
            raise ManifestError(f"{where}: layout {layout!r} is not one of {', '.join(LAYOUTS)}")
        start, end = _float(row.get("start_s"), where, "start_s"), _float(row.get("end_s"), where, "end_s")
        if start is not None and end is not None and end <= start:
            raise ManifestError(f"{where}: end_s ({end}) must be after start_s ({start})")
        baseline = _float(row.get("baseline_m"), where, "baseline_m")
        if baseline is not None and not 0.01 <= baseline <= 1.0:
            raise ManifestError(f"{where}: baseline_m {baseline} is outside 0.01-1.0 m")
        projection = row.get("projection", "") or None
        if projection is not None and projection not in PROJECTIONS:
            raise ManifestError(f"{where}: projection {projection!r} is not one of {', '.join(PROJECTIONS)}")
        fov = _float(row.get("fov_deg"), where, "fov_deg")
        if fov is not None and not 60.0 <= fov <= 360.0:
            raise ManifestError(f"{where}: fov_deg {fov} is outside 60-360 degrees")
        sources.append(Source(
            video_id=vid, url=url, title=row.get("title", ""), caption=row.get("caption", ""),
            city=row.get("city", ""), license=row.get("license", ""), start_s=start, end_s=end,
            baseline_m=baseline, layout=layout, projection=projection, fov_deg=fov))
    return sources


def write_manifest(path: str | Path, sources: list[Source]) -> None:
    """Write sources as CSV, atomically."""
    from .workspace import atomic_write_text

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(REQUIRED) + list(OPTIONAL), lineterminator="\n")
    writer.writeheader()
    for s in sources:
        writer.writerow(s.to_row())
    atomic_write_text(Path(path), buf.getvalue())
