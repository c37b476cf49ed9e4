"""Scale-out benchmark: the odometry and shard stages of the sample on a local Ray with 1 and
with 2 worker CPUs (each item one task), and the local executor's pool beside it; speed-ups
are wall-time ratios. The driver, Ray's own processes and the workers share the 2 cores."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path


def _run(ws_src: Path, manifest: Path, executor: str, jobs: int) -> float:
    from stereourban.runner.pipeline import GRAPH, load_config
    from stereourban.runner.executor import StageContext, run_stage
    from stereourban.manifest import load_manifest
    from stereourban.stages import odometry, shard
    from stereourban.workspace import Workspace

    with tempfile.TemporaryDirectory() as d:
        ws = Path(d) / "ws"
        shutil.copytree(ws_src, ws, ignore=shutil.ignore_patterns("shards", "samples", "odometry"))
        cfg = load_config("pipelines/sample.toml")
        cfg.executor.progress = False
        ctx = StageContext(Workspace(ws), cfg, force=True)
        sources = load_manifest(manifest)
        t0 = time.perf_counter()
        for st in (odometry.STAGE, shard.STAGE):
            run_stage(st, sources, ctx, later=GRAPH.downstream(st.name), jobs=jobs, progress=False, executor=executor)
        return time.perf_counter() - t0


def bench(ws_src: Path = Path("data/sample"), manifest: Path = Path("manifests/sample.csv")) -> dict:
    if not (ws_src / "ledger.sqlite").is_file():
        return {}
    out = {"stages": ["odometry", "shard"], "items": 2}
    out["local_1_s"] = round(_run(ws_src, manifest, "local", 1), 2)
    out["local_2_s"] = round(_run(ws_src, manifest, "local", 2), 2)
    out["local_speedup"] = round(out["local_1_s"] / out["local_2_s"], 2)
    try:
        import ray
    except ImportError:
        out["ray"] = "not installed (pip install 'stereourban[ray]')"
        return out
    for cpus in (1, 2):
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"TQDM_DISABLE": "1"}})
        try:
            _run(ws_src, manifest, "ray", 1)  # warm the workers (imports) once
            out[f"ray_{cpus}_s"] = round(_run(ws_src, manifest, "ray", 1), 2)
        finally:
            ray.shutdown()
    out["ray_speedup"] = round(out["ray_1_s"] / out["ray_2_s"], 2)
    return out
