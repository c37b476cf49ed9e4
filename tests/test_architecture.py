"""The layout: stages stand alone, the graph is declared once, settings are checked at load,
completeness comes from outputs records, and the shard schema describes itself."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

import stagekit
from stereourban.config import ConfigError
from stereourban.dataset import schema
from stereourban.runner.executor import StageContext, run_stage
from stereourban.manifest import Source
from stereourban.runner.pipeline import GRAPH, PipelineConfig, load_config
from stereourban.stages.base import Outcome, Stage
from stereourban.stages.graph import Graph
from stereourban.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
MODULES = sorted(".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
                 for p in (REPO / "stereourban").rglob("*.py") if p.name != "__main__.py")


def test_every_module_imports_alone():
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    # one fresh interpreter per stage module (the ones most likely to lean on an import order)
    for m in [m for m in MODULES if m.startswith("stereourban.stages.")]:
        r = subprocess.run([sys.executable, "-c", code, m], capture_output=True, text=True)
        assert r.returncode == 0, f"{m}: {r.stderr[-500:]}"
    r = subprocess.run([sys.executable, "-c", code, *MODULES], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-500:]


def test_the_import_graph_has_no_circle():
    tool = next((p for p in (REPO.parent / "shared" / "tools" / "import_cycles.py",
                             Path("/work/shared/tools/import_cycles.py")) if p.is_file()), None)
    if tool is None:
        pytest.skip("shared/tools/import_cycles.py not found")
    r = subprocess.run([sys.executable, str(tool), "stereourban"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "no import circles", r.stdout


def test_the_architecture_page_shows_the_graph_as_declared():
    assert GRAPH.diagram() in (REPO / "docs" / "architecture.md").read_text()
    assert GRAPH.names == ["download", "probe", "rectify", "filter", "odometry", "shard"]
    assert GRAPH.downstream("rectify") == ["filter", "odometry", "shard"] and GRAPH.downstream("shard") == []


def _later_stage(task, ctx):
    return Outcome()


@dataclasses.dataclass
class _LaterSettings:
    depth_m: float = 1.0


def test_a_new_stage_is_one_record_and_one_line_in_the_graph():
    extra = Stage("later", "clip", _later_stage, upstream="odometry", settings=_LaterSettings)
    g = Graph([*GRAPH.stages, extra])
    cfg_cls, _, ray_cls = g.config_classes(__name__)
    cfg = cfg_cls()
    assert cfg.later.depth_m == 1.0 and cfg.executor.ray.later.num_cpus == 1.0  # its tables
    assert "later" in g.downstream("rectify") and g.downstream("later") == []
    with pytest.raises(ValueError, match="not an earlier stage"):
        Graph([GRAPH.stages[0], Stage("x", "clip", _later_stage, upstream="nowhere")])


@pytest.mark.parametrize("toml, message", [
    ("[rectify]\ncodec = 'prores'\n", r"rectify.codec: unknown codec 'prores' \(choose from h264, ffvhuff\)"),
    ("[shard]\ncontext = 1\n", r"'?shard.context must be >= 2"),
    ("[shard]\narrived_steps = [11, 6]\n", r"shard.arrived_steps must be two numbers \(low <= high\)"),
    ("[shard]\ndepth_disparities = 40\n", r"shard.depth_disparities must be a multiple of 16"),
    ("[filter]\nscorers = ['motion', 'clip']\n", r"filter.scorers: unknown scorer\(s\) 'clip'"),
    ("[odometry.colmap]\nrate_hz = 0\n", r"odometry.colmap.rate_hz must be > 0"),
    ("[executor.ray.rectify]\nnum_gpu = 1\n", r"unknown config key 'executor.ray.rectify.num_gpu' \(did you mean"),
    ("[odometry]\ngrid = [4, 3]\nkeyframe_max_translation_m = 0.2\n", None),  # every VO field is settable
])
def test_settings_are_checked_where_declared_at_load(tmp_path, toml, message):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    if message is None:
        cfg = load_config(p)
        assert cfg.odometry.grid == [4, 3] and cfg.odometry.keyframe_max_translation_m == 0.2
        return
    with pytest.raises(ConfigError, match=message) as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_a_changed_output_is_redone_whatever_the_ledger_says(tmp_path):
    ctx = StageContext(Workspace(tmp_path / "ws"), PipelineConfig())
    src = [Source("v0", "/nowhere/0.mp4"), Source("v1", "/nowhere/1.mp4")]
    assert run_stage(stagekit.STAGE, src, ctx, progress=False).done == 2
    rec = ctx.workspace.outputs("echo", "v0")
    assert list(rec) == ["out/v0.txt"] and rec["out/v0.txt"]["bytes"] > 0
    stagekit.out_path(ctx.workspace, "v0").write_text("x")  # truncated behind the ledger's back
    again = run_stage(stagekit.STAGE, src, ctx, progress=False)
    assert (again.done, again.skipped) == (1, 1)


def test_the_shard_schema_is_data_and_readers_check_it():
    dims = schema.dims_for(5, 5, 192, True)
    desc = schema.describe(dims)
    cols = {c["name"]: c for c in desc["columns"]}
    assert cols["past_xy"]["length"] == 10 and cols["tracks_xy"]["length"] == 5 * 192 * 2
    assert cols["context_jpeg"]["length"] == 4 and cols["pose"]["shape"] == [4, 4] and cols["scenarios"]["length"] is None
    assert all(c["unit"] is not None and c["doc"] for c in desc["columns"])
    rec = {"schema_version": schema.SCHEMA_VERSION, "schema": desc}
    assert schema.check_record(rec, "W/shards") == dims
    with pytest.raises(schema.SchemaMismatch, match="schema version 1, this stereourban reads version 2: repack"):
        schema.check_record({"schema_version": 1}, "W/shards")
    bad = {"schema_version": schema.SCHEMA_VERSION,
           "schema": dict(desc, columns=[dict(c, length=3) if c["name"] == "target_xy" else c for c in desc["columns"]])}
    with pytest.raises(schema.SchemaMismatch, match="target_xy holds 3 values a row, the schema says 2"):
        schema.check_record(bad, "W/shards")
    with pytest.raises(ValueError, match=r"unknown columns \['colour'\]"):
        schema.make_row(colour=1)
