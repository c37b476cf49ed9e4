"""Qwen2-VL scorer: P('Yes') from one forward pass over the next-token logits.

Built on transformers' own ``Qwen2VLForConditionalGeneration`` (Qwen2.5-VL checkpoints that
load into the same class work the same way). Inputs are prepared without torchvision:
``Qwen2VLImageProcessorPil`` (numpy/PIL) turns each sampled frame into patches, and the
prompt is Qwen2-VL's chat format with one ``<|vision_start|><|image_pad|>...<|vision_end|>``
run per frame (as many pads as the frame has merged patches), then the video's title and
caption and the question. The score is softmax over the 'Yes' and 'No' token logits at the
last position: no text is generated or parsed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import setting

QUESTIONS = {
    "walking": ("Is this an egocentric video of a person walking forward toward a destination, "
                "not standing still, shopping, talking to someone, sightseeing or riding a vehicle? "
                "Answer Yes or No."),
    "crossing": "Is the person crossing a street or standing at a crosswalk or traffic light? Answer Yes or No.",
    "crowd": "Are there many people around the person, more than five? Answer Yes or No.",
}
DOWNLOAD_HINT = "download it with `huggingface-cli download {model} --local-dir PATH` and set filter.qwen2vl.model = PATH"


@dataclass
class Qwen2VLFilterConfig:
    """The Qwen2-VL scorer (``[filter.qwen2vl]``); only runs when "qwen2vl" is in filter.scorers."""

    model: str = "Qwen/Qwen2-VL-2B-Instruct"  # hub id (from the local HF cache) or a local folder
    dtype: str = setting("auto", choices=("auto", "float32", "bfloat16", "float16"), what="dtype")  # auto: bfloat16 on GPU, float32 on CPU
    device: str = "auto"  # auto, cpu, cuda, cuda:1, ...
    frames: int = setting(4, at_least=1)  # frames per window, as separate images
    max_pixels: int = setting(200704, at_least=784)  # per frame, after resizing (256 * 28 * 28)
    threshold: float = setting(0.5, at_least=0, at_most=1)  # P(yes) to keep a window
    batch_size: int = setting(4, at_least=1)  # windows per forward pass
    questions: list[str] = setting(factory=lambda: ["crossing", "crowd"], choices=("crossing", "crowd"),
                                   what="question")  # scenario questions stored too


class ScorerUnavailable(RuntimeError):
    """The model or a dependency is missing; raised before any clip is scored."""


def _looks_local(model: str) -> bool:
    return model.startswith((".", "/", "~")) or os.sep in model.strip("/").split("/", 1)[-1] or Path(model).exists()


def check_available(model: str) -> None:
    """Fail early and clearly when the weights are not where the config says."""
    try:
        import transformers  # noqa: F401
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil  # noqa: F401
    except ImportError as e:  # pragma: no cover - transformers is a core dependency
        raise ScorerUnavailable(f"the qwen2vl scorer needs transformers>=5 ({e})") from None
    if _looks_local(model):
        p = Path(model).expanduser()
        if not (p / "config.json").is_file() or not (list(p.glob("*.safetensors")) or list(p.glob("*.bin"))):
            raise ScorerUnavailable(f"Qwen2-VL model not found at {p} (needs config.json and *.safetensors); "
                                    + DOWNLOAD_HINT.format(model="Qwen/Qwen2-VL-2B-Instruct"))
        return
    from huggingface_hub import try_to_load_from_cache

    if not isinstance(try_to_load_from_cache(model, "config.json"), str):
        raise ScorerUnavailable(f"model {model!r} is not in the local Hugging Face cache and cannot be fetched "
                                f"here; " + DOWNLOAD_HINT.format(model=model))


def _device_dtype(device: str, dtype: str):
    import torch

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if dtype == "auto":
        dtype = "bfloat16" if device.startswith("cuda") else "float32"
    try:
        return torch.device(device), getattr(torch, dtype)
    except (AttributeError, RuntimeError) as e:
        raise ScorerUnavailable(f"bad filter.qwen2vl device/dtype {device!r}/{dtype!r}: {e}") from None


class Qwen2VLScorer:
    """Loads once (per worker process) and scores windows of frames with a caption."""

    def __init__(self, model: str, device: str = "auto", dtype: str = "auto", max_pixels: int = 200704):
        check_available(model)
        import torch
        from transformers import AutoTokenizer, Qwen2VLForConditionalGeneration
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        self.torch = torch
        self.device, self.dtype = _device_dtype(device, dtype)
        path = str(Path(model).expanduser()) if _looks_local(model) else model
        local = {"local_files_only": True}
        self.model = Qwen2VLForConditionalGeneration.from_pretrained(path, dtype=self.dtype, **local).to(self.device).eval()
        self.tokenizer = AutoTokenizer.from_pretrained(path, **local)
        self.images = Qwen2VLImageProcessorPil.from_pretrained(path, **local)
        self.max_pixels = max_pixels
        self.merge = self.model.config.vision_config.spatial_merge_size
        self.image_token_id = self.model.config.image_token_id
        self.pad_id = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else 0
        ids = [self.tokenizer.encode(w, add_special_tokens=False) for w in ("Yes", "No")]
        if any(len(i) == 0 for i in ids):
            raise ScorerUnavailable(f"the tokenizer of {model} has no 'Yes'/'No' tokens")
        self.yes_id, self.no_id = ids[0][0], ids[1][0]

    def prompt(self, grids: list[tuple[int, int, int]], title: str, caption: str, question: str) -> str:
        """Qwen2-VL's chat format: system, then the frames, the text and the question."""
        vision = "".join("<|vision_start|>" + "<|image_pad|>" * (t * h * w // self.merge ** 2) + "<|vision_end|>"
                         for t, h, w in grids)
        text = (f"These are {len(grids)} frames, in time order, from a first-person video.\n"
                f"Title: {title}\nCaption: {caption}\n{QUESTIONS.get(question, question)}")
        return ("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
                f"<|im_start|>user\n{vision}{text}<|im_end|>\n<|im_start|>assistant\n")

    def _encode(self, frames: list[np.ndarray], title: str, caption: str, question: str) -> dict[str, Any]:
        size = {"longest_edge": self.max_pixels, "shortest_edge": min(self.images.size["shortest_edge"], self.max_pixels)}
        px = self.images(images=[np.asarray(f) for f in frames], size=size, return_tensors="pt")
        grids = [tuple(int(v) for v in g) for g in px["image_grid_thw"]]
        ids = self.tokenizer(self.prompt(grids, title, caption, question), add_special_tokens=False)["input_ids"]
        return {"ids": ids, "pixel_values": px["pixel_values"], "grid": px["image_grid_thw"]}

    def score(self, windows: list[tuple[list[np.ndarray], str, str]], question: str = "walking",
              batch_size: int = 4) -> list[float]:
        """P(yes) per window; each window is (frames RGB uint8, title, caption)."""
        out: list[float] = []
        for i in range(0, len(windows), batch_size):
            out.extend(self._score_batch([self._encode(f, t, c, question) for f, t, c in windows[i:i + batch_size]]))
        return out

    def _score_batch(self, items: list[dict[str, Any]]) -> list[float]:
        torch = self.torch
        n = max(len(x["ids"]) for x in items)
        ids = torch.full((len(items), n), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(items), n), dtype=torch.long)
        for b, x in enumerate(items):  # left padding: the last position is every prompt's last token
            ids[b, n - len(x["ids"]):] = torch.tensor(x["ids"])
            mask[b, n - len(x["ids"]):] = 1
        types = (ids == self.image_token_id).int() * mask.int()
        with torch.inference_mode():
            logits = self.model(
                input_ids=ids.to(self.device), attention_mask=mask.to(self.device),
                pixel_values=torch.cat([x["pixel_values"] for x in items]).to(self.device, self.dtype),
                image_grid_thw=torch.cat([x["grid"] for x in items]).to(self.device),
                mm_token_type_ids=types.to(self.device), use_cache=False).logits[:, -1, :]
        two = torch.stack([logits[:, self.yes_id], logits[:, self.no_id]], dim=1).float()
        return [float(p) for p in torch.softmax(two, dim=1)[:, 0].cpu()]


_CACHE: dict[tuple, Qwen2VLScorer] = {}


def get_scorer(model: str, device: str, dtype: str, max_pixels: int) -> Qwen2VLScorer:
    """One loaded model per process (and per settings): weights load once per worker."""
    global LOADS
    key = (model, device, dtype, max_pixels)
    if key not in _CACHE:
        _CACHE[key] = Qwen2VLScorer(model, device, dtype, max_pixels)
        LOADS += 1
    return _CACHE[key]


LOADS = 0  # models this process has loaded (the ledger records it: one per worker is the goal)


def frames_for_window(start: float, end: float, n: int) -> list[float]:
    """The ``n`` sample times spread evenly over a window (frame centres)."""
    step = (end - start) / n
    return [start + step * (k + 0.5) for k in range(n)] if n > 0 and end > start else []

