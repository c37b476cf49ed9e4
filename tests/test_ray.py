"""The Ray executor on a local Ray instance: the same outcomes and files as the local
executor, failures isolated per item, and a worker killed mid-write leaves nothing a re-run
would trust."""

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

import stagekit  # noqa: E402
from stereourban.runner.pipeline import PipelineConfig  # noqa: E402
from stereourban.runner.executor import StageContext, run_stage  # noqa: E402
from stereourban.ledger import Ledger  # noqa: E402
from stereourban.manifest import Source  # noqa: E402
from stereourban.stages import download, filter as filter_stage, odometry, probe, rectify, shard  # noqa: E402
from stereourban.workspace import Workspace  # noqa: E402
from test_shard import shard_ctx  # noqa: E402

TESTS = Path(__file__).resolve().parent
STAGES = [download.STAGE, probe.STAGE, rectify.STAGE, filter_stage.STAGE, odometry.STAGE, shard.STAGE]
def timing(stage: str, key: str) -> bool:
    """Wall-clock figures differ run to run; everything else must not."""
    return key.endswith("seconds") or key == "rows_per_s" or (stage == "odometry" and key == "fps")


@pytest.fixture(scope="module")
def local_ray():
    path = os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, "TQDM_DISABLE": "1"}})
    yield
    ray.shutdown()


def ledger_view(ws: Workspace) -> dict:
    with Ledger(ws.ledger_path) as led:
        out = {}
        for e in led.entries():
            figs = {k: v for k, v in e.figures.items() if not timing(e.stage, k)}
            out[(e.stage, e.item)] = (e.status, e.reason, figs)
        return out


def files_view(ws: Workspace) -> dict:
    roots = [ws.root / "odometry", ws.root / "samples", ws.root / "shards"]
    return {str(p.relative_to(ws.root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for r in roots for p in sorted(r.rglob("*")) if p.is_file() and not p.name.endswith(".png")}


def test_the_pipeline_on_ray_equals_the_local_executor(local_ray, render, tmp_path):
    mp4 = render("o-walk", preset="walk", eye_width=960, eye_height=960, seconds=6.0, gop_s=1.0)  # as test_odometry
    sources = [Source("a", str(mp4)), Source("b", str(mp4), baseline_m=0.065)]
    views = {}
    for kind in ("local", "ray"):
        ctx = shard_ctx(tmp_path / kind)
        for st in STAGES:
            s = run_stage(st, sources, ctx, progress=False, executor=kind, jobs=2)
            assert s.failed == 0, (kind, st.name, s.failures)
        views[kind] = (ledger_view(ctx.workspace), files_view(ctx.workspace))
    assert views["ray"][0] == views["local"][0]  # same ledger entries: statuses, reasons, figures
    assert views["ray"][1] == views["local"][1]  # byte-identical trajectories, parts and shards
    assert sum(k.startswith("shards/") and k.endswith(".parquet") for k in views["ray"][1]) >= 1
    # a re-run on Ray does nothing new: every item is skipped, the shards stay as they are
    ctx = shard_ctx(tmp_path / "ray")
    for st in STAGES:
        s = run_stage(st, sources, ctx, progress=False, executor="ray")
        assert s.done == 0 and s.skipped > 0
    assert files_view(ctx.workspace) == views["ray"][1]


def test_a_raising_task_fails_its_item_only(local_ray, tmp_path):
    ctx = StageContext(Workspace(tmp_path / "ws"), PipelineConfig())
    sources = [Source("good", "x", title="ok"), Source("bad", "x", title="fail"), Source("boom", "x", title="crash"),
               Source("skip", "x", title="filter")]
    s = run_stage(stagekit.STAGE, sources, ctx, progress=False, executor="ray")
    assert (s.done, s.failed, s.filtered) == (1, 2, 1)
    with Ledger(ctx.workspace.ledger_path) as led:
        got = {e.item: (e.status, e.reason) for e in led.entries("echo")}
    assert got["good"][0] == "done" and got["bad"] == ("failed", "told to fail")
    assert got["boom"][0] == "failed" and "ZeroDivisionError" in got["boom"][1]
    assert (ctx.workspace.root / "logs" / "echo" / "boom.log").is_file()  # the traceback, as locally


def writers(path: Path) -> list[int]:
    """PIDs of the processes that have ``path`` open (from /proc)."""
    pids = []
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            if any(os.readlink(fd) == str(path) for fd in fd_dir.iterdir()):
                pids.append(int(fd_dir.parent.name))
        except OSError:
            continue
    return pids


def test_a_worker_killed_mid_write_leaves_no_output_and_the_rerun_completes(local_ray, tmp_path):
    cfg = PipelineConfig()
    cfg.executor.ray.default.max_retries = 0  # the echo stage has no table of its own; no automatic retry
    ws = Workspace(tmp_path / "ws")
    ctx = StageContext(ws, cfg)
    out = stagekit.out_path(ws, "slow")
    killed = []

    def killer():  # find the worker writing the temporary file and kill -9 it
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            tmps = list(out.parent.glob(".tmp-*")) if out.parent.is_dir() else []
            if tmps and tmps[0].stat().st_size > 1_000_000:
                for pid in writers(tmps[0]):
                    os.kill(int(pid), signal.SIGKILL)
                    killed.append(int(pid))
            time.sleep(0.05)

    th = threading.Thread(target=killer)
    th.start()
    s = run_stage(stagekit.STAGE, [Source("slow", "x", title="slow")], ctx, progress=False, executor="ray")
    th.join()
    assert killed and s.failed == 1 and "worker process died" in s.failures[0][1]
    assert not out.exists()  # the half-written file never got its final name
    s = run_stage(stagekit.STAGE, [Source("slow", "x", title="slow")], ctx, progress=False, executor="ray")
    assert s.done == 1 and out.stat().st_size == 40_000_000


def test_the_default_install_runs_without_ray(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"  # any `import ray` now fails
            "from stereourban.cli import app\n"
            "from typer.testing import CliRunner\n"
            "r = CliRunner().invoke(app, ['run', '--help'])\n"
            "assert r.exit_code == 0 and '--executor' in r.output, r.output\n"
            "import stereourban.stages, stereourban.runner.executor\n")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).returncode == 0


def test_the_qwen2vl_filter_runs_on_an_actor_pool_loading_weights_once(local_ray, render, tmp_path):
    from test_odometry import make_ctx, pipeline as run_pipeline

    from tiny_qwen import build_tiny_qwen2vl

    model = build_tiny_qwen2vl(tmp_path / "tiny-qwen2vl")
    mp4 = render("o-walk", preset="walk", eye_width=960, eye_height=960, seconds=6.0, gop_s=1.0)  # as test_odometry
    ctx = make_ctx(tmp_path / "ws")
    sources = [Source(v, str(mp4)) for v in ("q1", "q2", "q3")]
    run_pipeline(ctx, sources, stages=(download.STAGE, probe.STAGE, rectify.STAGE))
    cfg = ctx.config
    cfg.filter.scorers = ["motion", "qwen2vl"]
    cfg.filter.qwen2vl.model, cfg.filter.qwen2vl.device = str(model), "cpu"
    cfg.filter.qwen2vl.max_pixels, cfg.filter.qwen2vl.threshold = 112 * 112, 0.0
    cfg.filter.motion.min_speed_mps = 0.0
    cfg.executor.ray.actors = 1
    s = run_stage(filter_stage.STAGE, sources, ctx, progress=False, executor="ray")
    assert s.failed == 0 and s.done == 3, (s, ledger_view(ctx.workspace))
    with Ledger(ctx.workspace.ledger_path) as led:
        procs = [e.figures["scorer_process"] for e in led.entries("filter")]
    assert len(procs) == 3 and len({p["pid"] for p in procs}) == 1  # one actor scored every clip
    assert all(p["model_loads"] == 1 for p in procs) and procs[0]["pid"] != os.getpid()  # loaded once, remotely


def test_evaluate_on_an_actor_pool_gives_the_local_numbers(local_ray, tmp_path):
    from policydata import make_shards
    from test_policy import tiny

    from stereourban.policy.evaluate import evaluate
    from stereourban.policy.train import train

    shards = make_shards(tmp_path / "pol", train_videos=3, test_videos=2, rows=40)
    tc, mc = tiny(5)
    train(shards, tmp_path / "run", tc, mc, progress=False)
    local = evaluate(tmp_path / "run", shards, "test", device="cpu", predictions=tmp_path / "l.parquet")
    remote = evaluate(tmp_path / "run", shards, "test", device="cpu", predictions=tmp_path / "r.parquet",
                      executor="ray", actors=2)
    assert remote == local
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "r.parquet").equals(pq.read_table(tmp_path / "l.parquet"))
