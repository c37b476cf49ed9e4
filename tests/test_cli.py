"""The command line end to end, in subprocesses, as a user runs it."""

import json
import os
import shutil
import subprocess
import sys

import pytest


def cli(*args, cwd=None):
    env = {**os.environ, "TQDM_DISABLE": "1"}
    return subprocess.run([sys.executable, "-m", "stereourban", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600)


def test_help_lists_the_stage_commands():
    r = cli("--help")
    assert r.returncode == 0
    for name in ("run", "download", "probe", "inspect", "synth", "sample", "discover"):
        assert name in r.stdout


def test_bad_manifest_and_config_fail_before_writing_anything(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("video_id,url\nok,a.mp4\n../evil,b.mp4\n")
    ws = tmp_path / "ws"
    r = cli("run", "--manifest", m, "--workspace", ws)
    assert r.returncode == 2 and "m.csv:3: video_id '../evil'" in r.stderr
    assert not ws.exists()
    m.write_text("video_id,url\nok,a.mp4\n")
    c = tmp_path / "c.toml"
    c.write_text("[probe]\ncheck_frame = 3\n")
    r = cli("download", "--manifest", m, "--workspace", ws, "--config", c)
    assert r.returncode == 2 and "unknown config key 'probe.check_frame'" in r.stderr
    assert not ws.exists()
    r = cli("run", "--manifest", m, "--workspace", ws, "--executor", "spark")
    assert r.returncode == 2 and "executor 'spark' is not one of: local, ray" in r.stderr


@pytest.fixture
def mixed_manifest(tmp_path, render):
    files = tmp_path / "files"
    files.mkdir()
    shutil.copyfile(render("sbs"), files / "good.mp4")
    shutil.copyfile(render("wide", eye_width=320, eye_height=360), files / "wide.mkv")  # wrong extension
    shutil.copyfile(render("dup", layout="dup"), files / "mono.mp4")
    (files / "empty.mp4").write_bytes(b"")
    (files / "garbage.mp4").write_bytes(os.urandom(20_000))
    m = tmp_path / "m.csv"
    m.write_text("video_id,url,title\n"
                 "good,files/good.mp4,Good walk\n"
                 "wide,files/wide.mkv,\n"
                 "mono,files/mono.mp4,\n"
                 "empty,files/empty.mp4,\n"
                 "garbage,files/garbage.mp4,\n"
                 "missing,files/missing.mp4,\n")
    return m


def test_run_records_every_item_and_exits_nonzero_only_for_failures(tmp_path, mixed_manifest):
    ws = tmp_path / "ws"
    r = cli("run", "--manifest", mixed_manifest, "--workspace", ws, "--quiet")
    assert r.returncode == 1, r.stderr
    assert "download: 5 done, 0 filtered, 1 failed" in r.stderr
    assert "probe: 2 done, 1 filtered, 2 failed" in r.stderr
    rep = json.loads(cli("inspect", "--workspace", ws, "--json").stdout)
    v = {x["video_id"]: x["stages"] for x in rep["videos"]}
    assert v["good"]["probe"]["status"] == "done" and v["good"]["probe"]["figures"]["layout"] == "sbs"
    assert v["wide"]["probe"]["figures"]["eye"] == "320x360"
    assert v["mono"]["probe"]["status"] == "filtered" and "mono: both halves identical" in v["mono"]["probe"]["reason"]
    assert v["empty"]["probe"]["status"] == "failed" and "empty file (0 bytes)" in v["empty"]["probe"]["reason"]
    assert v["garbage"]["probe"]["status"] == "failed" and "not a readable media file" in v["garbage"]["probe"]["reason"]
    assert v["missing"]["download"]["status"] == "failed" and "local file not found" in v["missing"]["download"]["reason"]
    assert v["missing"]["probe"]["status"] == "upstream"  # download failed: probe will not run
    assert rep["counts"]["probe"] == {"done": 2, "filtered": 1, "failed": 2, "upstream": 1}
    assert (ws / "config.toml").is_file() and (ws / "videos" / "good" / "probe.json").is_file()

    # the human view names the reasons
    table = cli("inspect", "--workspace", ws).stdout
    assert "mono: both halves identical" in table and "local file not found" in table

    # a re-run skips what is finished and retries only the failures
    r = cli("run", "--manifest", mixed_manifest, "--workspace", ws, "--quiet")
    assert r.returncode == 1
    assert "download: 0 done, 0 filtered, 1 failed, 5 skipped" in r.stderr
    assert "probe: 0 done, 0 filtered, 2 failed, 3 skipped" in r.stderr


def test_exit_zero_when_everything_is_done_or_deliberately_filtered(tmp_path, render):
    shutil.copyfile(render("sbs"), tmp_path / "a.mp4")
    shutil.copyfile(render("dup", layout="dup"), tmp_path / "b.mp4")
    m = tmp_path / "m.jsonl"
    m.write_text('{"video_id": "a", "url": "a.mp4"}\n{"video_id": "b", "url": "b.mp4"}\n')
    r = cli("run", "--manifest", m, "--workspace", tmp_path / "ws", "--quiet", "--jobs", "2")
    assert r.returncode == 0, r.stderr
    assert "probe: 1 done, 1 filtered, 0 failed" in r.stderr
    r = cli("probe", "--workspace", tmp_path / "ws", "--quiet")  # no --manifest: the workspace's own
    assert r.returncode == 0 and "probe: 0 done, 0 filtered, 0 failed, 2 skipped" in r.stderr, r.stderr


def test_every_command_speaks_one_vocabulary(tmp_path):
    """One flag per concept across all commands: --out for what a command writes, --jobs for any
    count of parallel workers, --eye-size and --fov-deg for the synthetic eye, --device optional
    (auto unless told), --manifest optional on the stage commands."""
    import typer
    from typer.testing import CliRunner

    from stereourban.cli import app

    group = typer.main.get_command(app)
    seen = {}
    for name, cmd in group.commands.items():
        for p in cmd.params:
            opts = [o for o in p.opts if o.startswith("--")]
            seen.setdefault(p.name, set()).update(opts[:1])
            assert not {"--workers", "--actors", "--output", "--out-dir", "--eye", "--fov"} & set(opts[:1]), (name, opts)
            if p.name in ("device",):
                assert p.default is None, (name, "the device rule: auto unless a flag or the config says")
            if p.name == "manifest" and name not in ("sample", "corpus"):
                assert not p.required, (name, "stage commands default to W/manifest.csv")
    assert seen["out"] == {"--out"} and seen["jobs"] == {"--jobs"} and seen["eye_size"] == {"--eye-size"}
    assert seen["fov"] == {"--fov-deg"} and seen["workspace"] == {"--workspace"}
    runner = CliRunner()
    res = runner.invoke(app, ["report", "--workspace", str(tmp_path)])  # a folder no run wrote
    assert res.exit_code == 2 and "is not a workspace (no ledger.sqlite)" in res.output
    assert not (tmp_path / "report").exists()
    res = runner.invoke(app, ["corpus", "--videos", "10", "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and ("pipelines/corpus.toml: [shard] val_videos names corpus-012, corpus-013, which a "
                                   "corpus of 10 walks (corpus-000 to corpus-009) does not have") in res.output


def test_synth_command_renders_with_ground_truth(tmp_path):
    r = cli("synth", tmp_path, "--preset", "stand", "--seconds", "0.5", "--fps", "10", "--eye-size", "64x72",
            "--jobs", "1", "--quiet", "--name", "s")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s.mp4").is_file() and (tmp_path / "s.gt" / "left.tum").is_file()
    rig = json.loads((tmp_path / "s.gt" / "rig.json").read_text())
    assert (rig["frame_width"], rig["frame_height"], rig["frames"]) == (128, 72, 5)
    r = cli("synth", tmp_path, "--preset", "jog", "--quiet")
    assert r.returncode == 2 and "unknown preset 'jog'" in r.stderr


def test_a_404_through_yt_dlp_fails_only_its_row_and_sets_the_exit_status(tmp_path, render):
    from httpserver import MediaServer

    www = tmp_path / "www"
    www.mkdir()
    shutil.copyfile(render("sbs"), www / "walk.mp4")
    with MediaServer(www) as srv:
        m = tmp_path / "m.csv"
        m.write_text(f"video_id,url\nok,{srv.url}/walk.mp4\ngone,{srv.url}/gone.mp4\n")
        r = cli("download", "--manifest", m, "--workspace", tmp_path / "ws", "--quiet")
    assert r.returncode == 1
    assert "download: 1 done, 0 filtered, 1 failed" in r.stderr and "failed gone: yt-dlp:" in r.stderr
    assert "HTTP Error 404" in r.stderr
    assert (tmp_path / "ws" / "videos" / "ok" / "source.media").read_bytes() == (www / "walk.mp4").read_bytes()


def test_a_dual_fisheye_camera_original_through_the_command_line(tmp_path):
    """synth writes an untagged dual-fisheye WebM; the manifest's projection/fov_deg columns place
    it, a row without them is refused with the reason, and inspect shows what was found."""
    r = cli("synth", tmp_path, "--preset", "walk", "--seconds", "1", "--fps", "10", "--eye-size", "320",
            "--projection", "fisheye", "--fov", "190", "--meta", "none", "--container", "webm", "--codec", "vp9",
            "--jobs", "1", "--quiet", "--name", "cam")
    assert r.returncode == 0, r.stderr
    m = tmp_path / "m.csv"
    m.write_text("video_id,url,projection,fov_deg\nplaced,cam.webm,fisheye,190\nguessed,cam.webm,,\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[probe]\nmin_eye_px = 64\n")
    ws = tmp_path / "ws"
    for stage in ("download", "probe"):
        r = cli(stage, "--manifest", m, "--workspace", ws, "--config", cfg, "--quiet")
        assert r.returncode == 0, r.stderr  # a refusal is deliberate: exit 0
    rep = json.loads(cli("inspect", "--workspace", ws, "--json").stdout)
    v = {x["video_id"]: x["stages"]["probe"] for x in rep["videos"]}
    assert v["placed"]["status"] == "done", v["placed"]
    f = v["placed"]["figures"]
    assert (f["projection"], f["container"], f["codec"], f["bit_depth"], f["fov_deg"]) == (
        "fisheye", "matroska", "vp9", 8, "190x190")
    assert v["guessed"]["status"] == "filtered" and "set projection=fisheye and fov_deg" in v["guessed"]["reason"]
    table = cli("inspect", "--workspace", ws).stdout
    assert "projection=fisheye" in table
