"""Person detection for the crowd and proximity tags.

Default: OpenCV's HOG people detector (Dalal-Triggs, built into OpenCV: nothing to
download). It finds people from about 100 px tall up (its window is 64 x 128). Optional:
a torchvision Faster R-CNN when torchvision and a local weights file are present
(``people.detector = "torchvision"``, ``people.weights = /path/to/fasterrcnn.pth``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..config import setting


class DetectorUnavailable(RuntimeError):
    """The configured detector cannot run here (missing package or weights); the message says why."""


@dataclass
class PeopleSettings:
    """The person detector behind the crowd and proximity tags (``[shard.people]``)."""

    # hog (built into OpenCV), torchvision (needs torchvision and local weights)
    detector: str = setting("hog", choices=("hog", "torchvision"), what="people.detector")
    weights: str = ""  # torchvision: a local fasterrcnn_resnet50_fpn state dict; nothing is downloaded
    hit_threshold: float = 0.0  # HOG SVM margin; higher = fewer, surer detections
    win_stride: int = setting(4, at_least=1)  # HOG window step, px
    scale: float = setting(1.05, above=1)  # HOG image pyramid step
    min_score: float = setting(0.5, at_least=0, at_most=1)  # torchvision detection score
    crowd_min: int = setting(6, at_least=1)  # 'crowd' from this many people (the reference: more than 5)
    proximity_area_px: float = setting(40000.0, above=0)  # 'proximity': a box larger than this at 640x360, scaled


class HOGPeople:
    def __init__(self, s: PeopleSettings):
        self.s = s
        self.hog = cv2.HOGDescriptor()
        self.hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(K, 4) boxes x, y, w, h in pixels."""
        st = (self.s.win_stride, self.s.win_stride)
        boxes, _ = self.hog.detectMultiScale(rgb, hitThreshold=self.s.hit_threshold, winStride=st, padding=(8, 8),
                                             scale=self.s.scale)
        return np.asarray(boxes, np.float32).reshape(-1, 4)


class TorchvisionPeople:
    def __init__(self, s: PeopleSettings):
        try:
            import torch
            from torchvision.models.detection import fasterrcnn_resnet50_fpn
        except ImportError as e:
            raise DetectorUnavailable(f"people.detector 'torchvision' needs torchvision ({e})") from None
        if not s.weights or not Path(s.weights).is_file():
            raise DetectorUnavailable(f"people.detector 'torchvision' needs people.weights, a local file "
                                      f"(got {s.weights!r}); nothing is downloaded")
        self.torch = torch
        self.model = fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None)
        self.model.load_state_dict(torch.load(s.weights, map_location="cpu", weights_only=True))
        self.model.eval()
        self.s = s

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        x = self.torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0
        with self.torch.no_grad():
            out = self.model([x])[0]
        keep = (out["labels"] == 1) & (out["scores"] >= self.s.min_score)  # COCO class 1: person
        b = out["boxes"][keep].numpy()
        return np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], axis=1).astype(np.float32).reshape(-1, 4)


def make_detector(s: PeopleSettings):
    if s.detector == "hog":
        return HOGPeople(s)
    if s.detector == "torchvision":
        return TorchvisionPeople(s)
    raise DetectorUnavailable(f"unknown people.detector {s.detector!r} (hog, torchvision)")


# the reference thresholds (NOTES.md) were set at 640 x 360-ish frames
REF_AREA_PX = 640 * 360


def people_tags(boxes: np.ndarray, width: int, height: int, crowd_min: int = 6,
                proximity_area_px: float = 40000.0) -> list[str]:
    """'crowd': at least ``crowd_min`` people (the reference: more than 5); 'proximity': a
    person box larger than ``proximity_area_px`` at 640x360, scaled with the image area."""
    tags = []
    if len(boxes) >= crowd_min:
        tags.append("crowd")
    area = boxes[:, 2] * boxes[:, 3] if len(boxes) else np.zeros(0)
    if len(area) and area.max() > proximity_area_px * (width * height) / REF_AREA_PX:
        tags.append("proximity")
    return tags
