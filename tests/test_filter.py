"""The clip filter: motion check on the synthetic presets, the real Qwen2-VL classes on a tiny
model, cached scores, window logic and calibration."""

import json
import subprocess
import sys

import numpy as np
import pytest

from stereourban.runner.pipeline import PipelineConfig
from stereourban.stages.rectify import RectifyConfig
from stereourban.runner.executor import StageContext, run_stage
from stereourban.filters import motion
from stereourban.filters.calibrate import calibrate
from stereourban.filters.qwen2vl import Qwen2VLScorer, ScorerUnavailable, check_available
from stereourban.ledger import Ledger
from stereourban.manifest import Source
from stereourban.stages import download, filter as filter_stage, probe, rectify
from stereourban.stages.filter import merge_spans, plan_windows
from stereourban.workspace import Workspace
from tiny_qwen import build_tiny_qwen2vl


def test_windows_and_spans_on_hand_made_decisions():
    assert plan_windows(0, 34, 10) == [(0, 10), (10, 20), (20, 34)]  # a 4 s tail joins the last window
    assert plan_windows(0, 36, 10)[-1] == (30, 36)
    w = [{"start_s": a, "end_s": a + 10, "keep": k} for a, k in zip(range(0, 70, 10), [1, 1, 0, 1, 0, 1, 1])]
    kept, short = merge_spans(w, 15)
    assert kept == [[0, 20], [50, 70]] and short == [[30, 40]]


def test_motion_decisions_on_hand_made_summaries():
    assert motion.decide({"tracked_share": 1, "speed_mps": 1.3, "forward": 0.95, "turn_dps": 3}, 0.5, 0.5, 0.5)[0]
    keep, why = motion.decide({"tracked_share": 1, "speed_mps": 0.05, "forward": 0.2, "turn_dps": 30}, 0.5, 0.5, 0.5)
    assert not keep and why.startswith("standing, looking around or turning in place: median speed 0.05")
    keep, why = motion.decide({"tracked_share": 1, "speed_mps": 1.0, "forward": -0.9, "turn_dps": 2}, 0.5, 0.5, 0.5)
    assert not keep and "not walking forward" in why
    keep, why = motion.decide({"tracked_share": 0.2, "pairs": 10}, 0.5, 0.5, 0.5)
    assert not keep and why.startswith("motion unknown")
    pairs = [motion.PairMotion(i, i + 0.5, v, 0.9, 2.0, 50) for i, v in enumerate([1.0, 1.2, None, 1.4])]
    pairs[2] = motion.PairMotion(2, 2.5, None, None, None, 0)
    s = motion.window_summary(pairs)
    assert s["tracked"] == 3 and s["speed_mps"] == 1.2 and s["tracked_share"] == 0.75


def make_ctx(root, **filt):
    cfg = PipelineConfig()
    cfg.executor.progress = False
    cfg.rectify = RectifyConfig(min_clip_s=1.0)
    cfg.filter.window_s, cfg.filter.min_span_s = 2.0, 2.0
    for k, v in filt.items():
        setattr(cfg.filter, k, v)
    return StageContext(Workspace(root), cfg)


def entries(ctx, stage="filter"):
    with Ledger(ctx.workspace.ledger_path) as led:
        return {e.item: e for e in led.entries(stage)}


@pytest.fixture(scope="module")
def presets(tmp_path_factory, render):
    walk = render("f-walk", preset="walk", eye_width=640, eye_height=640, seconds=4.0, gop_s=1.0)
    stand = render("f-stand", preset="stand", eye_width=640, eye_height=640, seconds=4.0, gop_s=1.0)
    ctx = make_ctx(tmp_path_factory.mktemp("filter") / "ws")
    src = [Source("walk", str(walk), title="Main Street walk"), Source("stand", str(stand))]
    for st in (download.STAGE, probe.STAGE, rectify.STAGE, filter_stage.STAGE):
        run_stage(st, src, ctx, progress=False)
    return ctx, src


def test_motion_keeps_walking_and_drops_standing_with_the_figures(presets):
    ctx, _ = presets
    e = entries(ctx)
    walk, stand = e["walk-c000"], e["stand-c000"]
    assert walk.status == "done" and 0.8 < walk.figures["speed_mps"] < 1.7  # rendered at ~1.3 m/s
    assert walk.figures["kept_s"] == pytest.approx(4.0) and walk.figures["spans"] == [[0.0, 4.0]]
    assert stand.status == "filtered" and stand.figures["speed_mps"] < 0.2
    assert "median speed" in stand.reason and "< 0.5 m/s" in stand.reason
    dec = json.loads((ctx.workspace.clip_dir("walk-c000") / "filter.json").read_text())
    assert all(w["scores"]["motion"]["forward"] > 0.8 for w in dec["windows"])


def test_changing_a_threshold_re_decides_without_re_scoring(presets, monkeypatch):
    ctx, src = presets
    cache = ctx.workspace.clip_dir("walk-c000") / "scores" / "motion.json"
    before = cache.read_text()

    def no_rescoring(*a, **k):
        raise AssertionError("motion was re-scored")

    monkeypatch.setattr(motion, "pair_motion", no_rescoring)
    cfg = ctx.config
    cfg.filter.motion.min_speed_mps = 2.0
    run_stage(filter_stage.STAGE, src, StageContext(ctx.workspace, cfg, force=True), progress=False)
    assert entries(ctx)["walk-c000"].status == "filtered" and cache.read_text() == before
    cfg.filter.motion.min_speed_mps = 0.5
    run_stage(filter_stage.STAGE, src, StageContext(ctx.workspace, cfg, force=True), progress=False)
    assert entries(ctx)["walk-c000"].status == "done"


def test_calibration_reports_precision_and_recall(presets, tmp_path):
    ctx, _ = presets
    labels = tmp_path / "labels.csv"
    labels.write_text("clip_id,start_s,end_s,walking\nwalk-c000,,,1\nstand-c000,0,4,no\n")
    rep = calibrate(ctx.workspace, labels)["scorers"]["motion"]
    assert rep["windows"] == 4 and rep["walking"] == 2
    row = {r["threshold"]: r for r in rep["table"]}
    assert row[0.5]["precision"] == 1.0 and row[0.5]["recall"] == 1.0
    assert row[1.5]["recall"] == 0.0
    assert 0.2 <= rep["best"]["threshold"] <= 1.0


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    return build_tiny_qwen2vl(tmp_path_factory.mktemp("qwen") / "tiny-qwen2vl")


def test_qwen2vl_scores_are_probabilities_that_see_frames_and_caption(tiny_model):
    s = Qwen2VLScorer(str(tiny_model), device="cpu", max_pixels=112 * 112)
    rng = np.random.default_rng(0)
    a = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(4)]
    b = [np.ascontiguousarray(f[::-1]) for f in a]
    prompt = s.prompt([(1, 8, 10)] * 4, "Tokyo night walk", "Main Street market", "walking")
    assert "Caption: Main Street market" in prompt and prompt.count("<|vision_start|>") == 4
    assert prompt.count("<|image_pad|>") == 4 * 80 // 4  # merged 2x2 patches per frame
    pa, = s.score([(a, "Tokyo night walk", "Main Street")])
    pb, = s.score([(b, "Tokyo night walk", "Main Street")])
    pc, = s.score([(a, "Tokyo night walk", "market")])
    assert 0.0 < pa < 1.0
    assert pa != pb  # the frames reach the vision tower
    assert pa != pc  # the caption reaches the language model
    windows = [(a, "Tokyo night walk", "Main Street"), (b, "walk", "a much longer caption than the other one")]
    batched = s.score(windows, batch_size=2)
    single = [s.score([w])[0] for w in windows]
    assert np.allclose(batched, single, atol=1e-5)


def test_filter_cascade_with_qwen2vl_caches_and_answers_scenarios(presets, tiny_model):
    ctx, src = presets
    cfg = ctx.config
    cfg.filter.scorers = ["motion", "qwen2vl"]
    cfg.filter.qwen2vl.model, cfg.filter.qwen2vl.device = str(tiny_model), "cpu"
    cfg.filter.qwen2vl.max_pixels, cfg.filter.qwen2vl.threshold = 112 * 112, 0.0
    run_stage(filter_stage.STAGE, src, StageContext(ctx.workspace, cfg, force=True), progress=False)
    dec = json.loads((ctx.workspace.clip_dir("walk-c000") / "filter.json").read_text())
    q = dec["windows"][0]["scores"]["qwen2vl"]
    assert set(q) == {"walking", "crossing", "crowd"} and all(0 < v < 1 for v in q.values())
    stand = json.loads((ctx.workspace.clip_dir("stand-c000") / "filter.json").read_text())
    assert all("qwen2vl" not in w["scores"] for w in stand["windows"])  # the cascade never asked the VLM
    cfg.filter.qwen2vl.threshold = 1.0
    run_stage(filter_stage.STAGE, src, StageContext(ctx.workspace, cfg, force=True), progress=False)
    e = entries(ctx)["walk-c000"]
    assert e.status == "filtered" and "qwen2vl: P(walking)" in e.reason
    cfg.filter.scorers, cfg.filter.qwen2vl.threshold = ["motion"], 0.5


def test_missing_weights_fail_at_start_with_a_clear_message(tmp_path, render):
    with pytest.raises(ScorerUnavailable, match="Qwen2-VL model not found at .*download it with"):
        check_available(str(tmp_path / "nowhere"))
    with pytest.raises(ScorerUnavailable, match="not in the local Hugging Face cache"):
        check_available("Qwen/Qwen2-VL-2B-Instruct-not-cached")
    m = tmp_path / "m.csv"
    m.write_text(f"video_id,url\nv,{render('sbs')}\n")
    c = tmp_path / "c.toml"
    c.write_text(f'[filter]\nscorers = ["motion", "qwen2vl"]\n[filter.qwen2vl]\nmodel = "{tmp_path / "nowhere"}"\n')
    r = subprocess.run([sys.executable, "-m", "stereourban", "filter", "-m", m, "-w", tmp_path / "ws", "-c", c],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "filter.qwen2vl: Qwen2-VL model not found" in r.stderr
    assert not (tmp_path / "ws").exists()
