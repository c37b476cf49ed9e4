"""`stereourban serve`: the policy behind a FastAPI server, as the paper's robot deployment
streamed waypoints at 1 Hz.

POST /predict with the recent N left frames (base64 JPEG or PNG, oldest first, the current
last), their N positions in the current ground plane (x right, y forward, metres; the last
is 0, 0), the sub-goal, and for a model that uses depth the N right frames with the
intrinsics and baseline (depth by SGBM, as in the shards). Point tracks are computed here
between the given frames (LK), unless the client sends its own. Answer: the next H
waypoints and the arrival probability. A malformed request gets a 422 that says why.
"""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np
import torch
from pydantic import BaseModel, Field

from ..dataset import depth as depthmod
from ..dataset.tracks import grid, track_back
from . import checkpoint


class PredictRequest(BaseModel):
    frames: list[str] = Field(..., description="N left views, base64 JPEG/PNG, oldest first")
    positions: list[list[float]] = Field(..., description="N positions [x, y], metres, current ground plane")
    target: list[float] = Field(..., min_length=2, max_length=2, description="the sub-goal [x, y], metres")
    right_frames: list[str] | None = Field(None, description="N right views (stereo: depth by SGBM)")
    intrinsics: list[float] | None = Field(None, min_length=4, max_length=4, description="fx, fy, cx, cy of the frames")
    baseline_m: float | None = Field(None, gt=0)
    rate_hz: float | None = Field(None, gt=0, description="the frames' rate (1 / their spacing); checked against "
                                  "the label rate the model was trained on")


class PredictResponse(BaseModel):
    waypoints: list[list[float]]
    arrived_prob: float
    method: str = "policy"


def _image(b64: str, what: str) -> np.ndarray:
    from fastapi import HTTPException

    try:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64, validate=True), np.uint8), cv2.IMREAD_COLOR)
    except (ValueError, TypeError):
        img = None
    if img is None:
        raise HTTPException(422, f"{what}: not a base64 JPEG or PNG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def create_app(ckpt: str | Path, device: str = "cpu", backbone: torch.nn.Module | None = None):
    from fastapi import FastAPI, HTTPException

    model, meta = checkpoint.load(ckpt, device, backbone=backbone)
    cfg = model.cfg
    cols, rows = meta["extra"].get("track_grid") or [16, 12]
    app = FastAPI(title="StereoUrban policy", version="1")

    geometry = meta["extra"].get("label_geometry") or {}

    @app.get("/health")
    def health() -> dict:
        return {"status": "ok", "checkpoint": meta["path"], "step": meta["step"], "context": cfg.context,
                "horizon": cfg.horizon, "depth": cfg.depth, "tracks": cfg.tracks and not cfg.cls_only,
                "label_geometry": geometry}

    @app.post("/predict", response_model=PredictResponse)
    def predict(req: PredictRequest) -> PredictResponse:
        N = cfg.context
        trained_hz = geometry.get("rate_hz")
        if req.rate_hz is not None and trained_hz and abs(req.rate_hz - trained_hz) > 1e-6:
            raise HTTPException(422, f"rate_hz: this model was trained on labels at {trained_hz:g} Hz (frames "
                                     f"{1 / trained_hz:g} s apart); the request's frames are at {req.rate_hz:g} Hz")
        if len(req.frames) != N or len(req.positions) != N or any(len(p) != 2 for p in req.positions):
            raise HTTPException(422, f"this model takes {N} frames and {N} positions [x, y] (got "
                                     f"{len(req.frames)} frames, {len(req.positions)} positions)")
        imgs = [_image(f, f"frames[{i}]") for i, f in enumerate(req.frames)]
        if len({im.shape for im in imgs}) != 1:
            raise HTTPException(422, "frames differ in size")
        h, w = cfg.image_size
        small = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in imgs])
        batch = {"images": torch.from_numpy(small).permute(0, 3, 1, 2).float().div(255)[None],
                 "past": torch.tensor(req.positions, dtype=torch.float32)[None],
                 "target": torch.tensor(req.target, dtype=torch.float32)[None]}
        if cfg.depth:
            if not req.right_frames or len(req.right_frames) != N or req.intrinsics is None or req.baseline_m is None:
                raise HTTPException(422, f"this model uses stereo depth: send {N} right_frames, intrinsics and baseline_m")
            rights = [_image(f, f"right_frames[{i}]") for i, f in enumerate(req.right_frames)]
            ds = []
            for L, R in zip(imgs, rights):
                d = depthmod.stereo_depth(L, R, req.intrinsics[0], req.baseline_m)
                ds.append(depthmod.reduce(d, 160))
            batch["depth"] = torch.from_numpy(np.stack(ds))[None, :, None]
        if cfg.tracks and not cfg.cls_only:
            H0, W0 = imgs[0].shape[:2]
            gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in imgs]
            xy, vis = track_back(gray, grid(W0, H0, cols, rows), list(range(N)))
            batch["tracks"] = torch.from_numpy(xy / np.array([W0, H0], np.float32))[None]
            batch["vis"] = torch.from_numpy(vis)[None]
        with torch.no_grad():
            wp, logit = model(batch["images"], batch["past"], batch["target"], batch.get("depth"),
                              batch.get("tracks"), batch.get("vis"))
        return PredictResponse(waypoints=wp[0].tolist(), arrived_prob=float(torch.sigmoid(logit)[0]))

    return app
