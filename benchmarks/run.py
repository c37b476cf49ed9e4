"""`make bench`: speed of what the pipeline has so far, measured against its floor, as JSON.

- synth: render time per stereo frame (two 960x960 eyes) and a 10 s / 30 fps clip's
  projected wall time with 1 and 2 worker processes (target: a couple of minutes).
- decode: frames/s of a decode-only pass over the sample video (the pipeline's floor).
- probe: seconds per video, and its ratio to decoding the same file.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_render(frames: int = 6) -> dict:
    from stereourban.geometry.camera import Equirect
    from stereourban.synth.render import Renderer
    from stereourban.synth.video import SynthConfig, make_scene, render_video, trajectory

    cfg = SynthConfig(preset="walk", seconds=10.0)
    scene, _ = make_scene(cfg)
    t, left, right = trajectory(cfg)
    r, eye = Renderer(scene), Equirect(960, 960)
    r.render(eye, left[0], 0.0)
    idx = np.linspace(0, len(t) - 1, frames).astype(int)
    t0 = time.perf_counter()
    for i in idx:
        r.render(eye, left[i], float(t[i]))
        r.render(eye, right[i], float(t[i]))
    per_frame = (time.perf_counter() - t0) / frames
    out = {"eye": "960x960", "ms_per_stereo_frame_1_process": round(per_frame * 1000, 1),
           "projected_10s_30fps_clip_s_1_process": round(per_frame * 300, 1)}
    with tempfile.TemporaryDirectory() as d:  # measured end to end, encoding included
        short = SynthConfig(preset="walk", seconds=2.0)
        t0 = time.perf_counter()
        render_video(short, d, "b", jobs=2, progress=False)
        wall = time.perf_counter() - t0
    out["measured_2s_clip_s_2_processes"] = round(wall, 1)
    out["projected_10s_30fps_clip_s_2_processes"] = round(wall * 5, 1)
    return out


def bench_decode_and_probe(video: Path) -> dict:
    import av

    from stereourban.video.probe import probe

    t0 = time.perf_counter()
    n = 0
    with av.open(str(video)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for _ in c.decode(s):
            n += 1
    decode = time.perf_counter() - t0
    t0 = time.perf_counter()
    probe(video)
    pr = time.perf_counter() - t0
    return {"video": video.name, "frames": n, "decode_fps": round(n / decode, 1), "decode_s": round(decode, 2),
            "probe_s": round(pr, 2), "probe_over_decode": round(pr / decode, 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/report.json")
    ap.add_argument("--sample", default="data/sample-source/walk-01.mp4")
    args = ap.parse_args()
    report = {"machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version(),
                          "platform": platform.platform()}}
    report["synth_render"] = bench_render()
    sample = Path(args.sample)
    if not sample.is_file():
        from stereourban.synth.video import SynthConfig, render_video

        tmp = Path(tempfile.mkdtemp())
        sample = render_video(SynthConfig(seconds=4.0), tmp, "walk", jobs=2, progress=False)
    report["decode_and_probe"] = bench_decode_and_probe(sample)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    r, d = report["synth_render"], report["decode_and_probe"]
    print(f"synth: {r['ms_per_stereo_frame_1_process']} ms per 960x960 stereo frame; 10 s clip ~"
          f"{r['projected_10s_30fps_clip_s_2_processes']} s with 2 processes")
    print(f"decode floor: {d['decode_fps']} fps on {d['video']}; probe = {d['probe_over_decode']}x a full decode")
    print(f"report: {args.out}")


if __name__ == "__main__":
    main()
