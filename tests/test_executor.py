import subprocess
import sys
import textwrap
import time

import stagekit
from stereourban.runner.pipeline import PipelineConfig
from stereourban.runner.executor import StageContext, run_stage
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.workspace import TMP_PREFIX, Workspace, atomic_path


def sources(*modes):
    return [Source(f"v{i}", f"/nowhere/{i}.mp4", title=m) for i, m in enumerate(modes)]


def ctx(tmp_path, force=False):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    return StageContext(Workspace(tmp_path / "ws"), cfg, force)


def statuses(c):
    with Ledger(c.workspace.ledger_path) as led:
        return {e.item: (e.status, e.reason, e.attempts) for e in led.entries("echo")}


def test_failure_isolation_skip_and_force(tmp_path):
    c = ctx(tmp_path)
    src = sources("ok", "fail", "filter", "crash", "ok")
    s = run_stage(stagekit.STAGE, src, c, progress=False)
    assert (s.done, s.failed, s.filtered, s.skipped) == (2, 2, 1, 0)
    st = statuses(c)
    assert st["v0"][0] == "done" and st["v4"][0] == "done"
    assert st["v1"] == ("failed", "told to fail", 1)
    assert st["v2"][:2] == ("filtered", "not walking")
    assert st["v3"][0] == "failed" and st["v3"][1] == "ZeroDivisionError: boom"
    assert "Traceback" in (c.workspace.root / "logs" / "echo" / "v3.log").read_text()
    assert st["v0-c000"][0] == "done"  # per-clip children get their own rows
    first = stagekit.out_path(c.workspace, "v0").read_text()

    # re-run: done and filtered items are skipped, failed ones retried
    s = run_stage(stagekit.STAGE, src, c, progress=False)
    assert (s.done, s.failed, s.skipped) == (0, 2, 3)
    assert statuses(c)["v1"][2] == 2
    assert stagekit.out_path(c.workspace, "v0").read_text() == first

    # an output that vanished is redone even though the ledger says done
    stagekit.out_path(c.workspace, "v4").unlink()
    s = run_stage(stagekit.STAGE, src, c, progress=False)
    assert s.done == 1 and stagekit.out_path(c.workspace, "v4").is_file()

    # --force redoes everything
    s = run_stage(stagekit.STAGE, src, ctx(tmp_path, force=True), progress=False)
    assert s.skipped == 0 and s.done == 2 and stagekit.out_path(c.workspace, "v0").read_text() != first


def test_process_pool_records_a_dead_worker_and_finishes_the_rest(tmp_path):
    c = ctx(tmp_path)
    s = run_stage(stagekit.STAGE, sources("ok", "die", "ok", "fail", "ok"), c, jobs=2, progress=False)
    st = statuses(c)
    # the dead worker takes the pool down, but only the item that kills its process is blamed
    assert st["v1"][0] == "failed" and "worker process died" in st["v1"][1]
    assert st["v0"][0] == st["v2"][0] == st["v4"][0] == "done"
    assert st["v3"] == ("failed", "told to fail", 1)
    assert (s.done, s.failed) == (3, 2)


def test_kill_9_mid_write_leaves_no_output_and_rerun_completes(tmp_path):
    ws_root = tmp_path / "ws"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(stagekit.__file__.rsplit('/', 1)[0])!r})
        import stagekit
        from stereourban.runner.pipeline import PipelineConfig
        from stereourban.runner.executor import StageContext, run_stage
        from stereourban.manifest import Source
        from stereourban.workspace import Workspace
        cfg = PipelineConfig(); cfg.executor.progress = False
        run_stage(stagekit.STAGE, [Source("v0", "/x", title="slow")], StageContext(Workspace({str(ws_root)!r}), cfg))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    out = ws_root / "out"
    deadline = time.time() + 30
    while time.time() < deadline and not (out.is_dir() and any(out.iterdir())):
        time.sleep(0.05)
    time.sleep(0.5)
    proc.kill()
    proc.wait()
    assert not (out / "v0.txt").exists()  # only a temporary, never the final name
    assert any(p.name.startswith(TMP_PREFIX) for p in out.iterdir())
    ws = Workspace(ws_root)
    with Ledger(ws.ledger_path) as led:
        assert led.status("echo", "v0") == "pending"
    assert ws.clean_temporaries() >= 1
    c = ctx(tmp_path)
    s = run_stage(stagekit.STAGE, [Source("v0", "/x", title="slow")], c, progress=False)
    assert s.done == 1 and (out / "v0.txt").stat().st_size == 40_000_000
    assert not any(p.name.startswith(TMP_PREFIX) for p in out.iterdir())


def test_atomic_path_removes_temporary_on_error(tmp_path):
    target = tmp_path / "a" / "f.bin"
    try:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("writer died")
    except RuntimeError:
        pass
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_redoing_an_item_invalidates_its_later_stages(tmp_path):
    from stereourban.runner.pipeline import GRAPH
    from stereourban.stages import download

    c = ctx(tmp_path)
    with Ledger(c.workspace.ledger_path) as led:
        led.record("probe", "v0", "v0", "video", "done")
        led.record("rectify", "v0-c000", "v0", "clip", "done")
        led.record("probe", "v1", "v1", "video", "done")
    src = tmp_path / "a.mp4"
    src.write_bytes(b"x" * 10)
    run_stage(download.STAGE, [Source("v0", str(src))], c, later=GRAPH.downstream("download"), progress=False)
    with Ledger(c.workspace.ledger_path) as led:
        assert led.status("probe", "v0") == "pending" and led.status("rectify", "v0-c000") == "pending"
        assert led.status("probe", "v1") == "done"  # other videos keep theirs


def test_a_second_command_on_a_busy_workspace_is_refused_and_a_killed_holder_is_taken_over(tmp_path):
    import os
    import signal

    import pytest
    from typer.testing import CliRunner

    from stereourban.cli import app
    from stereourban.workspace import WorkspaceBusy

    ws = tmp_path / "ws"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from stereourban.workspace import Workspace
        with Workspace({str(ws)!r}).lock("stereourban run"):
            print("held", flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        manifest = tmp_path / "m.csv"
        manifest.write_text("video_id,url\nv,/nowhere.mp4\n")
        res = CliRunner().invoke(app, ["probe", "--manifest", str(manifest), "--workspace", str(ws)])
        assert res.exit_code == 2 and f"is in use by pid {holder.pid} since " in res.output, res.output
        assert "(stereourban run)" in res.output
        assert not (ws / "config.toml").exists()  # refused before it wrote anything
        with pytest.raises(WorkspaceBusy):
            with Workspace(ws).lock("library"):
                pass
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # a killed run: its lock goes with its process
        holder.wait()
    with Workspace(ws).lock("after"):
        assert '"command": "after"' in (ws / ".lock").read_text()
