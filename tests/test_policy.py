"""The bundled policy: metrics against hand-computed cases, training, resume, safetensors
checkpoints, evaluation against the baselines, and the FastAPI server."""

import base64
import json
import math
import pickle

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from policydata import corpus_shards, make_shards
from stereourban.cli import app
from stereourban.policy import checkpoint
from stereourban.policy.baselines import constant_velocity, straight_to_goal
from stereourban.policy.evaluate import evaluate
from stereourban.policy.metrics import per_sample, scenario_table
from stereourban.policy.model import Policy, PolicyConfig
from stereourban.policy.train import TrainConfig, load_train_config, train

TINY = dict(d_model=32, heads=2, grid=[3, 4], global_layers=1, track_layers=1)


def tiny(steps: int, **kw):
    tc = TrainConfig(max_steps=steps, batch_size=16, lr=3e-3, warmup_steps=10, val_every=100, ckpt_every=50,
                     num_workers=0, reduce=2, log_every=5)
    return tc, PolicyConfig(**{**TINY, **kw})


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("pol"))


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    tc, mc = tiny(250)
    res = train(shards, run, tc, mc, "stereo4dwalker", progress=False)
    return run, res


def test_metrics_match_hand_computed_cases():
    true = np.array([[[0, 1], [0, 2], [0, 3], [0, 4], [0, 5.0]],
                     [[0, 0.1], [0, 0.2], [0, 0.3], [0, 0.4], [0, 0.5]]])  # the 2nd never gets 1 m away
    pred = np.array([[[0, 1], [0, 2], [0, 3], [1, 4], [0, 2.0]],
                     [[1, 0], [1, 0], [1, 0], [1, 0], [1, 0.0]]])
    m = per_sample(pred, true, np.array([0.7, 0.2]), np.array([True, True]))
    assert m["l2_m"] == pytest.approx([3.0, math.hypot(1, 0.5)])  # largest per-step Euclidean error
    assert m["l2_maxabs_m"] == pytest.approx([3.0, 1.0])  # the other variant: largest coordinate error
    assert m["maoe_deg"][0] == pytest.approx(math.degrees(math.atan2(1, 4)))  # the worst step: (1, 4) vs (0, 4)
    assert math.isnan(m["maoe_deg"][1])  # 5th true waypoint within 1 m: left out of MAOE
    assert list(m["arrival_ok"]) == [1.0, 0.0]  # 0.7 >= 0.5 is 'arrived'; 0.2 is not


def test_scenario_table_layout_mean_and_all():
    m = {"l2_m": np.array([1.0, 2.0, 4.0]), "l2_maxabs_m": np.zeros(3), "maoe_deg": np.array([10.0, np.nan, 30.0]),
         "arrival_ok": np.array([1.0, 0.0, 1.0])}
    t = scenario_table(m, [["turn"], ["turn", "crowd"], ["other"]])
    assert list(t) == ["turn", "crossing", "detour", "proximity", "crowd", "other", "mean", "all"]
    assert t["turn"] == {"l2_m": 1.5, "maoe_deg": 10.0, "arrival_acc": 50.0, "count": 2}
    assert t["crossing"]["count"] == 0 and t["crossing"]["l2_m"] is None
    assert t["mean"]["l2_m"] == pytest.approx((1.5 + 2.0 + 4.0) / 3, abs=1e-4)  # unweighted over scenarios with samples
    assert t["all"]["l2_m"] == pytest.approx(7 / 3, abs=1e-4) and t["all"]["maoe_deg"] == pytest.approx(20.0)


def test_baselines_on_a_straight_walk():
    past = np.stack([np.zeros(5), 1.2 * (np.arange(5) - 4.0)], 1)[None]
    cv, arr = constant_velocity(past, np.array([[0, 4.0]]), 5)
    assert np.allclose(cv[0], [[0, 1.2 * k] for k in range(1, 6)]) and arr[0] == 1.0  # 4 m <= 5 * 1.2 m
    sg, arr = straight_to_goal(past, np.array([[3.0, 4.0]]), 5)
    assert np.allclose(sg[0, 0], [0.72, 0.96]) and np.allclose(sg[0, -1], [3.0, 4.0])  # stops on the 5 m goal


def test_training_reduces_the_loss_and_writes_a_run(trained):
    run, res = trained
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train_loss = [r["loss"] for r in rows if "loss" in r]
    assert np.mean(train_loss[-5:]) < 0.6 * np.mean(train_loss[:3])
    assert any("val_loss" in r for r in rows)
    assert (run / "loss.png").stat().st_size > 1000 and (run / "model.json").is_file() and (run / "train.toml").is_file()
    assert res["step"] == 250 and res["last_checkpoint"].endswith("step-0000250.safetensors")
    # validation chose a checkpoint: the lowest val MAOE of those logged, kept apart, what `evaluate RUN` scores
    vals = [r for r in rows if "val_loss" in r]
    best = json.loads((run / "best.json").read_text())
    assert best["value"] == min(r["val_maoe_deg"] for r in vals) and best["step"] in [r["step"] for r in vals]
    assert res["checkpoint"].endswith("best.safetensors") and checkpoint.resolve(run).name == "best.safetensors"
    assert checkpoint.read_meta(checkpoint.resolve(run))["step"] == best["step"]


def test_the_trained_policy_beats_constant_velocity_on_turns(trained, shards):
    run, _ = trained
    res = evaluate(run, shards, "test", ["constant-velocity", "straight-to-goal"], device="cpu")
    pol, cv = res["policy"], res["constant-velocity"]
    assert pol["turn"]["count"] > 20
    assert pol["turn"]["maoe_deg"] < cv["turn"]["maoe_deg"] and pol["all"]["maoe_deg"] < cv["all"]["maoe_deg"]
    assert pol["turn"]["l2_m"] < cv["turn"]["l2_m"]


def test_resume_continues_from_the_saved_step(shards, tmp_path):
    tc, mc = tiny(20)
    train(shards, tmp_path / "r", tc, mc, progress=False)
    tc2, mc2 = tiny(30)
    res = train(shards, tmp_path / "r", tc2, mc2, progress=False)
    rows = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "loss" in r]
    assert res["step"] == 30 and steps[:4] == [5, 10, 15, 20] and steps[4:] == [25, 30]  # no step run twice
    with pytest.raises(Exception, match="another model config"):
        train(shards, tmp_path / "r", tc2, PolicyConfig(**{**TINY, "d_model": 64}), progress=False)


def test_checkpoints_load_without_pickle(trained, monkeypatch):
    run, _ = trained
    path = checkpoint.resolve(run)
    head = path.read_bytes()[:8]
    assert int.from_bytes(head, "little") < 10_000_000  # a safetensors header length, not a pickle/zip magic

    def no(*a, **k):
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "loads", no)
    monkeypatch.setattr(pickle, "load", no)
    monkeypatch.setattr(torch, "load", no)
    model, meta = checkpoint.load(path)
    assert meta["step"] == 250 and model.cfg.d_model == 32


def test_evaluate_cli_json_and_predictions(trained, shards, tmp_path):
    run, _ = trained
    pred = tmp_path / "pred.parquet"
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(run), "--shards", str(shards), "--json",
                                   "--predictions", str(pred), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert set(out) == {"policy", "constant-velocity", "straight-to-goal"}
    assert set(out["policy"]) == {"turn", "crossing", "detour", "proximity", "crowd", "other", "mean", "all"}
    assert set(out["policy"]["all"]) == {"l2_m", "maoe_deg", "arrival_acc", "count"}
    t = pq.read_table(pred)
    assert t.column_names == ["clip_id", "timestamp_s", "pred_xy", "arrived_prob"] and t.num_rows == 120
    assert str(t.schema.field("pred_xy").type) == "list<element: float>" and len(t["pred_xy"][0].as_py()) == 10
    # anyone can recompute the metrics from the predictions
    lab = pq.read_table(shards / "test-00000.parquet", columns=["future_xy", "arrived"])
    m = per_sample(np.asarray(t["pred_xy"].to_pylist()).reshape(-1, 5, 2), np.asarray(lab["future_xy"].to_pylist()).reshape(-1, 5, 2),
                   np.asarray(t["arrived_prob"]), np.asarray(lab["arrived"]))
    assert float(m["l2_m"].mean()) == pytest.approx(out["policy"]["all"]["l2_m"], abs=1e-3)


def test_cli_train_citywalker_preset(shards, tmp_path):
    cfg = tmp_path / "t.toml"
    cfg.write_text('preset = "citywalker"\n[train]\nreduce = 2\nnum_workers = 0\nbatch_size = 8\n'
                   "[model]\nd_model = 32\nheads = 2\ngrid = [3, 4]\nglobal_layers = 1\n")
    res = CliRunner().invoke(app, ["train", "--shards", str(shards), "--out", str(tmp_path / "cw"), "--config", str(cfg),
                                   "--max-steps", "3", "-q"])
    assert res.exit_code == 0, res.output
    assert "validation l2_m" in res.output and f"checkpoint: {tmp_path / 'cw'}" in res.output  # the run's table
    model, meta = checkpoint.load(tmp_path / "cw")
    assert model.cfg.cls_only and not model.cfg.depth and not model.cfg.tracks
    bad = CliRunner().invoke(app, ["train", "--shards", str(shards), "--out", str(tmp_path / "x"), "--preset", "nope"])
    assert bad.exit_code == 2 and "unknown model preset" in bad.output


def test_server_answers_with_the_right_shapes_and_rejects_malformed(trained):
    from fastapi.testclient import TestClient

    from stereourban.policy.serve import create_app

    run, _ = trained
    client = TestClient(create_app(run))
    img = base64.b64encode(cv2.imencode(".jpg", np.full((120, 160, 3), 100, np.uint8))[1].tobytes()).decode()
    body = {"frames": [img] * 5, "right_frames": [img] * 5, "positions": [[0, -4.8], [0, -3.6], [0, -2.4], [0, -1.2], [0, 0]],
            "target": [3.0, 8.0], "intrinsics": [80, 80, 79.5, 59.5], "baseline_m": 0.063}
    r = client.post("/predict", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert np.asarray(out["waypoints"]).shape == (5, 2) and 0.0 <= out["arrived_prob"] <= 1.0
    assert client.post("/predict", json={**body, "positions": [[0, 0]] * 3}).status_code == 422  # wrong N
    assert client.post("/predict", json={**body, "target": [1.0]}).status_code == 422
    assert client.post("/predict", json={**body, "frames": ["not an image"] * 5}).status_code == 422
    r = client.post("/predict", json={k: v for k, v in body.items() if k != "right_frames"})
    assert r.status_code == 422 and "right_frames" in r.text  # this model uses stereo depth
    assert client.get("/health").json()["horizon"] == 5


def test_dinov2_backbone_through_transformers():
    from transformers import Dinov2Config, Dinov2Model

    from stereourban.policy.model import DINOv2Patches

    dino = Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                                    patch_size=14, image_size=56))
    cfg = PolicyConfig(**TINY, backbone="dinov2", dinov2_size=[56, 70])
    model = Policy(cfg, backbone=DINOv2Patches(cfg, dino))
    wp, logit = model(torch.rand(2, 5, 3, 60, 80), torch.zeros(2, 5, 2), torch.ones(2, 2), torch.rand(2, 5, 1, 30, 40) * 5,
                      torch.rand(2, 5, 16, 2), torch.ones(2, 5, 16, dtype=torch.bool))
    assert wp.shape == (2, 5, 2) and logit.shape == (2,)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert not any(n.startswith("backbone.dino.") for n in trainable)  # frozen


def test_train_config_rejects_unknown_keys(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text("[train]\nmax_step = 3\n")
    with pytest.raises(Exception, match="max_step"):
        load_train_config(p)


def test_a_checkpoint_refuses_labels_of_another_geometry_and_split_all_scores_every_row(tmp_path):
    two_hz = make_shards(tmp_path / "two", rate_hz=2.0, train_videos=3, test_videos=1, rows=20)
    one_hz = make_shards(tmp_path / "one", rate_hz=1.0, train_videos=3, test_videos=1, rows=20)
    tc, mc = tiny(3)
    train(two_hz, tmp_path / "run", tc, mc, "stereo4dwalker", progress=False)
    meta = checkpoint.read_meta(checkpoint.resolve(tmp_path / "run"))
    assert meta["extra"]["label_geometry"]["rate_hz"] == 2.0 and meta["extra"]["label_geometry"]["context"] == 5
    with pytest.raises(ValueError, match=r"another geometry .*rate_hz trained 2\.0, here 1\.0; stride_s trained 0\.5"):
        evaluate(tmp_path / "run", one_hz, "test")
    r = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(tmp_path / "run"), "--shards", str(one_hz), "--json"])
    assert r.exit_code == 2 and "rate_hz trained 2.0, here 1.0" in r.output
    # --split all: every row of a folder (a held-out set whose videos all hashed into one split)
    res = evaluate(tmp_path / "run", two_hz, "all", baselines=["constant-velocity"])
    assert res["policy"]["all"]["count"] == 4 * 20 and res["constant-velocity"]["all"]["count"] == 80
    from fastapi.testclient import TestClient

    from stereourban.policy.serve import create_app

    client = TestClient(create_app(tmp_path / "run"))
    assert client.get("/health").json()["label_geometry"]["rate_hz"] == 2.0
    img = base64.b64encode(cv2.imencode(".png", np.full((120, 160, 3), 90, np.uint8))[1].tobytes()).decode()
    req = {"frames": [img] * 5, "positions": [[0.0, 0.0]] * 5, "target": [0.0, 5.0], "right_frames": [img] * 5,
           "intrinsics": [80.0, 80.0, 79.5, 59.5], "baseline_m": 0.063, "rate_hz": 1.0}
    bad = client.post("/predict", json=req)
    assert bad.status_code == 422 and "trained on labels at 2 Hz" in bad.text
    assert client.post("/predict", json={**req, "rate_hz": 2.0}).status_code == 200


def test_on_a_tiny_corpus_validation_loss_falls_and_the_policy_beats_constant_velocity_on_held_out_walks(tmp_path):
    # the corpus's walks (seed 4: its 2 held-out walks and its val walk turn), labelled from ground truth
    shards = corpus_shards(tmp_path)
    from stereourban.dataset.shards import read_dataset

    splits = {s["video_id"]: s["split"] for s in read_dataset(shards)["sources"]}
    assert sorted(v for v, s in splits.items() if s == "test") == ["corpus-006", "corpus-007"]
    tc, mc = tiny(150, prior="velocity")  # the CPU recipe's waypoint head: a correction to constant velocity
    tc.val_every, tc.flip, tc.reduce = 0, 0.5, 4  # validation every epoch; mirror augmentation; 40x30 images
    res = train(shards, tmp_path / "run", tc, mc, "stereo4dwalker", progress=False)
    vals = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if "val_loss" in x]
    assert len(vals) >= 10 and all("epoch" in v and "train_loss" in v and "val_maoe_deg" in v for v in vals)
    assert min(v["val_loss"] for v in vals[-3:]) < 0.8 * vals[0]["val_loss"], [v["val_loss"] for v in vals]
    ev = evaluate(res["checkpoint"], shards, "test", ["constant-velocity"], device="cpu")
    pol, cv = ev["policy"], ev["constant-velocity"]
    assert pol["all"]["count"] == cv["all"]["count"] > 50 and pol["turn"]["count"] > 10
    for scen in ("all", "turn"):  # held-out walks: no row of them was trained on
        assert pol[scen]["maoe_deg"] < cv[scen]["maoe_deg"] and pol[scen]["l2_m"] < cv[scen]["l2_m"], (scen, pol, cv)
