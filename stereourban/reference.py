"""Reference pages generated from the code: every config key (``config_reference``) and every
shard column (``schema_reference``), as Markdown for the documentation site (``make docs``).

A key's meaning is the comment written beside its declaration (on its line, or the comment
lines right above it), so the declaration stays the one place that says it; a test keeps
``docs/reference/*.md`` equal to what these functions write.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import io
import tokenize
import typing
from typing import Any


@functools.cache  # one tokenizing of a class for all its fields
def _comments(cls: type) -> dict[str, str]:
    """{field name: its comment} of one dataclass's own body (none for a class made in code)."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    out: dict[str, str] = {}
    inline: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            inline[tok.start[0]] = tok.string.lstrip("#").strip()
    for i, line in enumerate(lines, 1):
        stripped = line.strip()
        if ":" not in stripped or stripped.startswith(("#", "@", "def ", "class ", '"')) or line[:4] != "    " \
                or line[4] == " ":
            continue
        name = stripped.split(":", 1)[0].strip()
        if not name.isidentifier():
            continue
        said = inline.get(i, "")
        k = i + 1  # a declaration over several lines: their comments too
        while k <= len(lines) and lines[k - 1].startswith("     ") and not said:
            said = inline.get(k, "")
            k += 1
        above, j = [], i - 1
        while j >= 1 and lines[j - 1].strip().startswith("#"):
            above.insert(0, lines[j - 1].strip().lstrip("#").strip())
            j -= 1
        out[name] = " ".join([*above, said]).strip()
    return out


def _meaning(cls: type, f: dataclasses.Field) -> str:
    if f.metadata.get("doc"):
        return f.metadata["doc"]
    name = f.name
    for klass in cls.__mro__:
        if dataclasses.is_dataclass(klass) and name in klass.__dict__.get("__annotations__", {}):
            said = _comments(klass).get(name, "")
            if said:
                return said
    return ""


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _bounds(meta: dict) -> str:
    said = []
    if "choices" in meta:
        said.append("one of " + ", ".join(f"`{c}`" for c in meta["choices"]))
    for key, op in (("at_least", ">="), ("above", ">"), ("at_most", "<=")):
        if key in meta:
            said.append(f"{op} {meta[key]:g}")
    if meta.get("pair"):
        said.append("low <= high")
    if "multiple_of" in meta:
        said.append(f"a multiple of {meta['multiple_of']}")
    if "size" in meta:
        said.append(f"{meta['size']} values")
    if "rule" in meta and callable(meta["rule"]):
        said.append((meta["rule"].__doc__ or meta["rule"].__name__).strip().splitlines()[0])
    return "; ".join(said)


def _show(v: Any) -> str:
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    return f"`{v}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _table(cls: type, prefix: str, rows: list[list[str]], nested: list[tuple[str, type]]) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints.get(f.name)
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            nested.append((f"{prefix}{f.name}", tp))
            continue
        rows.append([f"`{prefix}{f.name}`", _show(_default(f)), _cell(_bounds(dict(f.metadata))),
                     _cell(_meaning(cls, f))])


def config_reference() -> str:
    """Markdown: one table per config table of the pipeline, every key with its default, bounds and meaning."""
    from .runner.pipeline import PipelineConfig

    out = ["# Configuration reference", "",
           "Generated from the settings declarations (`stereourban/reference.py`); every key of a pipeline",
           "TOML (`pipelines/*.toml`, `--config`), its default, the bounds checked when a file is loaded,",
           "and what it means. `W/config.toml` holds the values a run used.", ""]
    queue: list[tuple[str, type]] = [("", PipelineConfig)]
    shown: dict[type, str] = {}
    while queue:
        name, cls = queue.pop(0)
        if cls in shown:  # e.g. every [executor.ray.<stage>]: the keys of [executor.ray.default]
            out += [f"## `[{name}]`", "", f"The keys of `[{shown[cls]}]`.", ""]
            continue
        shown[cls] = name
        rows: list[list[str]] = []
        nested: list[tuple[str, type]] = []
        _table(cls, "", rows, nested)
        queue[:0] = [(f"{name}.{n}" if name else n, c) for n, c in nested]
        if not rows:
            continue
        out += [f"## `[{name}]`" if name else "## top level", ""]
        doc = (cls.__doc__ or "").strip()
        if doc and not doc.startswith(cls.__name__ + "("):
            out += [" ".join(doc.split()), ""]
        out += ["| key | default | bounds | meaning |", "| --- | --- | --- | --- |"]
        out += ["| " + " | ".join(r) + " |" for r in rows]
        out.append("")
    return "\n".join(out)


def schema_reference() -> str:
    """Markdown: every shard column with its type, shape, unit and meaning (``dataset/schema.py``)."""
    from .dataset.schema import COLUMNS, DIMS, SCHEMA_VERSION

    out = ["# Shard schema", "",
           f"Generated from `stereourban/dataset/schema.py` (schema version {SCHEMA_VERSION}). Shapes are in the",
           "dataset's dimensions, resolved per dataset and stored in `_dataset.json`; flattened list columns",
           "are row-major (`past_xy` `[N, 2]` is x0, y0, x1, y1, ...). Columns marked *contract* are fixed.", "",
           "| dimension | meaning |", "| --- | --- |"]
    out += [f"| `{k}` | {_cell(v)} |" for k, v in DIMS.items()]
    out += ["", "| column | type | shape | unit | meaning |", "| --- | --- | --- | --- | --- |"]
    for c in COLUMNS:
        shape = "scalar" if not c.shape else "[" + ", ".join(map(str, c.shape)) + "]"
        doc = c.doc + (" (*contract*)" if c.contract else "") + ("" if c.part else " (added when packing)")
        out.append(f"| `{c.name}` | `{c.type}` | {shape} | {_cell(c.unit)} | {_cell(doc)} |")
    out.append("")
    return "\n".join(out)
