"""Hugging Face dataset cards: ``README.md`` with the YAML header the Hub and ``datasets`` read.

The header's ``configs`` name each table's files per split, so ``load_dataset(folder)`` (and the
Hub's viewer) finds train / validation / test without guessing from file names. Our split
``val`` is Hugging Face's ``validation``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from ..workspace import atomic_write_text
from .shards import SPLITS, read_dataset

HF_SPLIT = {"train": "train", "val": "validation", "test": "test"}
LICENSES = {"cc-by-4.0", "cc-by-sa-4.0", "cc-by-nc-4.0", "cc-by-nc-sa-4.0", "cc0-1.0", "mit", "apache-2.0"}


def hf_license(licences: list[str]) -> str:
    """The card's ``license``: the one licence every source shares, in the Hub's spelling, else 'other'."""
    spelled = {str(x).strip().lower() for x in licences if str(x).strip()}
    return spelled.pop() if len(spelled) == 1 and next(iter(spelled)) in LICENSES else "other"


def render(header: dict[str, Any], body: str) -> str:
    return "---\n" + yaml.safe_dump(header, sort_keys=False, allow_unicode=True) + "---\n\n" + body.strip() + "\n"


def split_files(names: list[str], table: str = "default") -> dict[str, Any]:
    """A ``configs`` entry from file names ``<split>-NNNNN.parquet`` (paths relative to the card)."""
    data_files = []
    for s in SPLITS:
        mine = sorted(n for n in names if Path(n).name.startswith(f"{s}-"))
        if mine:
            data_files.append({"split": HF_SPLIT[s], "path": mine})
    return {"config_name": table, "data_files": data_files}


def sources_table(sources: list[dict[str, Any]]) -> str:
    lines = ["| video | split | licence | URL |", "| --- | --- | --- | --- |"]
    lines += [f"| {s['video_id']} | {s.get('split', '')} | {s.get('license') or 'unknown'} | {s.get('url', '')} |"
              for s in sources]
    return "\n".join(lines)


def write_shards_card(shards_dir: str | Path, path: str | Path | None = None) -> Path:
    """The dataset card of a shard folder, next to it: ``SHARDS/../README.md`` by default, its
    ``configs`` pointing into the folder (``inspect --shards`` writes it). Not inside the folder:
    pandas and pyarrow read ``SHARDS`` as one dataset and refuse a file there that is no Parquet."""
    d = Path(shards_dir).resolve()
    path = Path(path).resolve() if path is not None else d.parent / "README.md"
    rel = Path(os.path.relpath(d, path.parent)).as_posix()
    rec = read_dataset(d)
    sources = rec.get("sources", [])
    header = {
        "license": hf_license([s.get("license", "") for s in sources]),
        "pretty_name": f"StereoUrban shards: {rec.get('name', d.name)}",
        "task_categories": ["robotics"],
        "tags": ["stereourban", "vr180", "stereo", "navigation", "waypoints"],
        "configs": [split_files([f"{rel}/{s['file']}" for s in rec["shards"]])],
    }
    counts = rec.get("counts", {})
    cols = "\n".join(f"- `{c['name']}` ({c['dtype']}, shape {c['shape']}, {c['unit'] or '-'}): {c['doc']}"
                     for c in rec.get("schema", {}).get("columns", []))
    body = f"""# {header['pretty_name']}

Rows of stereo navigation labels built by StereoUrban (`stereourban shard`) from VR180 walking videos:
rectified left/right JPEGs, depth, point tracks, the walker's past positions, future waypoints, a
sub-goal with its arrival label and scenario tags, on the source video's clock.

Rows: train {counts.get('train', 0)}, validation {counts.get('val', 0)}, test {counts.get('test', 0)}
(splits by video). Label rate {rec.get('config', {}).get('rate_hz')} Hz, context
{rec.get('config', {}).get('context')}, horizon {rec.get('config', {}).get('horizon')}.

```python
from datasets import load_dataset
ds = load_dataset("{path.parent}")                  # this card's configs
ds = load_dataset("parquet", data_dir="{d}")  # or the folder alone: splits from the file names
```

The pixels come from the source videos and carry their licences (the card's `license` is theirs
when all agree, else `other`):

{sources_table(sources)}

## Columns

{cols}
"""
    atomic_write_text(path, render(header, body))
    return path
