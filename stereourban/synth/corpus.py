"""The synthetic training corpus that ``make corpus`` builds (docs/policy.md, "Training corpus"): many
walks over varied streets, rendered small and run through the whole pipeline like any footage.

Each walk draws, from its own seed: the street's width, a right or a left turn into a side
street or a walk straight over its crossing, where that comes, obstacles passed on the
sidewalk (detours), a stop at the kerb (pauses), a quiet street or a crowd with near passers,
the walker's speed and height. Videos are named ``corpus-NNN``. Which walks validate and which
are held out for testing is said once, by the corpus's pipeline config (``pipelines/corpus.toml``,
``[shard] val_videos`` and ``test_videos``, which the shard stage splits by); ``CorpusConfig``
takes its split from there (``with_split``), so the rendered record and the shards cannot
disagree. Rendered once: a video whose ground truth records the same config is not rendered again.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..manifest import Source
from ..workspace import atomic_write_json
from .sample import render_set
from .video import SynthConfig


@dataclass
class CorpusConfig:
    videos: int = 18
    val: tuple[str, ...] = ()  # the validation walks: the pipeline config's [shard] val_videos
    test: tuple[str, ...] = ()  # the held-out walks: its [shard] test_videos
    seconds: float = 50.0  # per walk: at 1 Hz a row needs 4 s of context and 11 s of future
    fps: float = 10.0  # the label rate is 1 Hz; VO tracks a walk at 10 fps (docs/policy.md, "Training corpus")
    eye: int = 480  # square eyes, px: at 384 the VO's scale error passed 1 % (docs/policy.md, "Training corpus")
    seed: int = 0

    def names(self) -> list[str]:
        return [f"corpus-{i:03d}" for i in range(self.videos)]

    def split_of(self, name: str) -> str:
        return "test" if name in self.test else "val" if name in self.val else "train"

    def with_split(self, val_videos, test_videos) -> "CorpusConfig":
        """This corpus split as a pipeline config's ``[shard]`` says. Raises ValueError where it
        names a walk this corpus does not render, or one walk in both splits."""
        names = set(self.names())
        for split, named in (("val", val_videos), ("test", test_videos)):
            missing = [n for n in named if n not in names]
            if missing:
                raise ValueError(f"[shard] {split}_videos names {', '.join(missing)}, which a corpus of "
                                 f"{self.videos} walks (corpus-000 to corpus-{self.videos - 1:03d}) does not have")
        both = sorted(set(val_videos) & set(test_videos))
        if both:
            raise ValueError(f"[shard] names {', '.join(both)} in both val_videos and test_videos")
        return dataclasses.replace(self, val=tuple(val_videos), test=tuple(test_videos))


def walk_config(cc: CorpusConfig, index: int) -> tuple[SynthConfig, str]:
    """The ``index``-th walk of the corpus and its caption (what a walker would write under it)."""
    rng = np.random.default_rng([cc.seed, index])
    speed = float(rng.uniform(1.1, 1.5))
    length = cc.seconds * speed
    turn = 90.0 if rng.random() < 0.65 else 0.0
    first = float(rng.uniform(8.0, max(9.0, 0.55 * length)))
    crowd = rng.random() < 0.35
    detours = []
    if first >= 12.0 and rng.random() < 0.55:
        for s in sorted(rng.uniform(4.0, first - 4.0, size=int(rng.integers(1, 3)))):
            if not detours or s - detours[-1][0] > 7.0:  # sidesteps do not overlap
                detours.append([round(float(s), 2), 0.8 if rng.random() < 0.6 else -0.6])  # right, or left to the kerb
    pauses = []
    if rng.random() < 0.4:
        t0 = float(rng.uniform(6.0, cc.seconds - 12.0))
        pauses.append([round(t0, 2), round(float(rng.uniform(2.0, 4.0)), 2)])
    cfg = SynthConfig(preset="crowd" if crowd else "walk", seconds=cc.seconds, fps=cc.fps, eye_width=cc.eye,
                      eye_height=cc.eye, seed=1000 * (cc.seed + 1) + index, speed_mps=round(speed, 3),
                      camera_height_m=round(float(rng.uniform(1.5, 1.75)), 3),
                      pedestrians=int(rng.integers(18, 32)) if crowd else int(rng.integers(2, 9)),
                      street_half_m=round(float(rng.uniform(6.0, 11.0)), 2), turn_deg=turn,
                      first_straight_m=round(first, 2), mirror=bool(rng.random() < 0.5), detours=detours, pauses=pauses)
    width = "a narrow" if cfg.street_half_m < 7.5 else "a wide" if cfg.street_half_m > 9.5 else "a"
    what = (f"turning {'left' if cfg.mirror else 'right'} into a side street" if turn
            else "walking straight over the crossing of a side street")
    extras = [f"passing {len(detours)} obstacle{'s' if len(detours) > 1 else ''}" if detours else "",
              "waiting at the kerb" if pauses else "", "through the crowd" if crowd else ""]
    caption = ", ".join([f"Walking along {width} street", what, *[e for e in extras if e]]) + ", VR180 3D"
    return cfg, caption


def corpus_configs(cc: CorpusConfig) -> dict[str, tuple[SynthConfig, str]]:
    return {name: walk_config(cc, i) for i, name in enumerate(cc.names())}


def build_corpus(out_dir: str | Path, manifest: str | Path, cc: CorpusConfig | None = None, jobs: int = 2,
                 progress: bool = True) -> list[Source]:
    """Render the corpus's walks not rendered yet and write its manifest, and ``OUT/corpus.json``:
    the corpus config, each walk's split, caption, config and render time."""
    cc = cc or CorpusConfig()
    plan = corpus_configs(cc)
    out_dir = Path(out_dir)
    record_path = out_dir / "corpus.json"
    old = json.loads(record_path.read_text()).get("videos", {}) if record_path.is_file() else {}
    times: dict[str, float] = {}
    sources = render_set({k: c for k, (c, _) in plan.items()}, {k: cap for k, (_, cap) in plan.items()},
                         out_dir, manifest, jobs, progress, rendered=times)
    videos = {k: {"split": cc.split_of(k), "caption": cap, "seconds": c.seconds,
                  "render_s": times.get(k, old.get(k, {}).get("render_s")), "config": dataclasses.asdict(c)}
              for k, (c, cap) in plan.items()}
    atomic_write_json(record_path, {"corpus": dataclasses.asdict(cc), "videos": videos,
                                    "render_s": round(sum(v["render_s"] or 0 for v in videos.values()), 1),
                                    "hours": round(sum(v["seconds"] for v in videos.values()) / 3600, 3)})
    return sources
