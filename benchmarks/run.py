"""`make bench`: speed of what the pipeline has so far, measured against the real
alternatives and the decode floor in the same run, as JSON (benchmarks/report.json).

- rectify_per_eye: our precomputed-map remap vs FFmpeg's v360 filter vs py360convert.e2p for
  the same RGB eye and view, ms per eye and speed-ups (targets: >= 3x v360, >= 20x e2p), with
  the views' agreement and where e2p's time goes; 2880 px -> 960x720, 1920 and 960 px -> 640x480.
  rectify_per_eye_yuv420p: the same in the decoder's own format, which the stage remaps.
- rectify_stage: the whole stage on a clip vs a decode-only pass of the same clip (target
  <= 1.3x): on the sample (1920x960 H.264 from x264 ultrafast: the cheapest decode there is,
  so the worst case for the ratio), on a 3840x2160 H.264 source, and on a source like the 4K
  VR180 stream yt-dlp picks from YouTube (AV1, 3840x1920, ~12 Mb/s, decoded by libdav1d);
  for both output codecs (h264, the default, and lossless ffvhuff), each run right after a
  decode-only pass, the median ratio over the rounds.
- rectify_memory: peak RSS for a 3 s and a 12 s clip (flat: no clip held in memory).
- real_sources (issue 16): rectify_per_eye_mesh (a mesh-tagged 2880 px eye: the map's build
  once a clip, its distance from the equirect map, the per-frame remap against v360 and
  py360convert); rectify_stage_real (the stage over decode-only on the YouTube-like 4K AV1
  source and its mesh twin, and on a 5.7K HEVC camera original); rectify_memory_8k (peak RSS on
  a 7680x3840 10-bit HEVC source, for a 1 s and a 4 s clip).
- odometry: stereo VO frames/s (alone and with decoding; target >= 30 at 640x480) and its
  accuracy against ground truth (evo, SE(3); targets 0.5 % ATE and scale), with and without
  bundle adjustment, on the sample's two clips (run `make stages` first) and four more renders
  (made once into data/bench/vo), with the mean and worst over all; the pycolmap fallback on
  the sample's two.
- shards: shard writing on the sample's clips (rows/s, MB/s, time shares of decoding, JPEG,
  depth, tracks, people detection, Parquet) and random-access reading through the PyTorch
  dataset with 0 and 2 workers (run `make stages` first).
- policy: training samples/s, inference latency and peak memory of the default policy and the
  CLS-only baseline on this CPU, beside the paper's A100 figures.
- scale_out: the odometry and shard stages of the sample with 1 and 2 worker processes, on the
  local executor and on a local Ray (speed-ups).
- synth: render time per stereo frame and a 10 s / 30 fps clip's wall time.
- decode/probe: the sample's decode rate and probe's cost relative to it.
- report: the HTML report's cost against the run's stage time, and each clip's Rerun recording
  (`stereourban view`) against that clip's pipeline time (run `make stages` first).
- nuisances: the VO's ATE, scale error and speed on three walks rendered clean and with a
  rolling shutter, motion blur, exposure / white-balance steps, a streaming re-encode and all
  of them, the rolling-shutter model off and on (renders made once into data/bench/nuisance-views
  and data/bench/nuisance2, whose eyes average 2 x 2 rays a pixel).
- selfcal: the rig's self-calibration through the whole pipeline: six 960-px walks, each with its
  own lens misalignment, clean, with a camera's nuisances and streamed (and three of them streamed
  at 4K size, 1920-px eyes), and the six clean and 48 s long; scale error, ATE, the yaw
  against the truth and the stated uncertainty's coverage, off and on (data/bench/selfcal2: the
  beds average 2 x 2 rays a pixel).
- stereo_bias: the VO's stereo matches against the renderer's disparities on two of those walks
  (no misalignment, range maps at every frame; one ray a pixel and 2 x 2; data/bench/stereo_bias),
  and the VO's scale with its own matches, the true ones, and the true ones plus noise kept by a
  cut on the noisy or the true disparity, and self-calibrated free and with the yaw held at the
  truth: what the scale bias is made of.
- selfcal_truth: what the self-calibrated yaw error is made of, on four of the selfcal walks
  (clean, 12 s and 48 s) by exact truth (the bed's scene ray cast from rectify's pinhole at every
  frame the fit sees): the fit again with its right matches, its left tracks, both or only the
  exact observations; the stereo matches' errors far from depth edges and leaning toward a nearer
  surface, re-matched with 5-21 px windows and three photometric treatments; the left tracks'
  drift by age; the rectified views against pinhole views of the same cameras rendered straight.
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


SECTIONS = ("rectify", "real_sources", "odometry", "shards", "scale_out", "policy", "synth", "report", "training",
            "nuisances", "selfcal", "stereo_bias", "selfcal_truth")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/report.json")
    ap.add_argument("--sample", default="data/sample-source/walk-01.mp4")
    ap.add_argument("--only", default="", help=f"comma-separated sections to re-run ({', '.join(SECTIONS)}); "
                    "the others are kept from --out")
    args = ap.parse_args()
    only = [x for x in args.only.split(",") if x]
    unknown = sorted(set(only) - set(SECTIONS))
    if unknown:
        ap.error(f"--only: unknown section(s) {', '.join(unknown)} (choose from {', '.join(SECTIONS)})")
    want = lambda name: not only or name in only
    report = json.loads(Path(args.out).read_text()) if only and Path(args.out).is_file() else {}
    report["machine"] = {"cpus": __import__("os").cpu_count(), "python": platform.python_version(),
                         "platform": platform.platform()}
    from benchmarks import rectify as rb

    if want("rectify"):
        report["rectify_per_eye"] = [rb.per_eye(2880, 960, 720), rb.per_eye(1920, 640, 480), rb.per_eye(960, 640, 480)]
        report["rectify_per_eye_yuv420p"] = [rb.per_eye_yuv(2880, 960, 720), rb.per_eye_yuv(1920, 640, 480),
                                             rb.per_eye_yuv(960, 640, 480)]
        sample = Path(args.sample)
        if not sample.is_file():
            from stereourban.synth.video import SynthConfig, render_video

            tmp = Path(tempfile.mkdtemp())
            sample = render_video(SynthConfig(seconds=4.0), tmp, "walk", jobs=2, progress=False)
        report["decode_and_probe"] = bench_decode_and_probe(sample)
        crowd = sample.with_name("crowd-01.mp4")  # 960x1080 eyes: upscaled 2x it is YouTube's 16:9 VR180
        uhd = rb.make_uhd_source(crowd if crowd.is_file() else sample, Path("data/bench/uhd-3840x2160.mp4"))
        # at the default clip length (60 s): the sources looped without re-encoding
        long_sample = rb.loop_source(sample, Path("data/bench/sample-60s.mp4"), 5)
        long_uhd = rb.loop_source(uhd, Path("data/bench/uhd-60s.mp4"), 5)
        av1 = rb.make_av1_source(sample, Path("data/bench/av1-3840x1920.mp4"))
        long_av1 = rb.loop_source(av1, Path("data/bench/av1-60s.mp4"), 5)
        report["rectify_stage"] = [rb.stage_vs_decode(str(sample)), rb.stage_vs_decode(str(long_sample)),
                                   rb.stage_vs_decode(str(long_uhd)), rb.stage_vs_decode(str(long_av1))]
        report["rectify_memory"] = rb.memory_vs_length(str(sample))
    if want("real_sources"):  # issue 16: camera sizes, mesh twins, 8K memory
        from stereourban.video import mesh as M

        sample = Path(args.sample)
        report["rectify_per_eye_mesh"] = [rb.per_eye_mesh(2880, 960, 720)]
        av1 = rb.make_av1_source(sample, Path("data/bench/av1-3840x1920.mp4"))
        lattice = M.encode_mshp([M.equirect_lattice(180.0, 180.0)])
        av1_equi = rb.loop_source(av1, Path("data/bench/av1-60s.mp4"), 5)
        av1_mesh = rb.loop_source(av1, Path("data/bench/av1-60s-mesh.mp4"), 5, mesh=lattice)
        hevc = rb.make_hevc_source(sample, Path("data/bench/hevc-5760x2880.mp4"), (5760, 2880), 10.0)
        hevc_long = rb.loop_source(hevc, Path("data/bench/hevc-5760x2880-30s.mp4"), 3)
        report["rectify_stage_real"] = [
            dict(rb.stage_vs_decode(str(av1_equi), reps=2, codecs=("h264",)), tag="equi"),
            dict(rb.stage_vs_decode(str(av1_mesh), reps=2, codecs=("h264",)), tag="mesh twin"),
            dict(rb.stage_vs_decode(str(hevc_long), reps=2, codecs=("h264",)), tag="5.7K HEVC camera original")]
        k8 = rb.make_hevc_source(sample, Path("data/bench/hevc10-7680x3840.mp4"), (7680, 3840), 4.0, 80000,
                                 "yuv420p10le")
        report["rectify_memory_8k"] = {"source": "7680x3840 HEVC 10-bit, 4 s",
                                       **rb.memory_vs_length(str(k8), (1.0, 4.0))}
    if want("odometry"):
        from benchmarks import odometry as ob

        report["odometry"] = ob.bench()  # needs `make stages` (the sample workspace); empty otherwise
    if want("shards") and Path("data/sample/shards/_dataset.json").is_file():
        from benchmarks import shards as sb

        report["shards_write"] = sb.bench_write()
        report["shards_read"] = sb.bench_read()
    if want("scale_out"):
        from benchmarks import scale

        report["scale_out"] = scale.bench()
    if want("policy"):
        from benchmarks import policy as pb

        report["policy"] = pb.bench()
    if want("synth"):
        report["synth_render"] = bench_render()
    if want("report"):
        from benchmarks import report as rpb

        report["report"] = rpb.bench()  # needs `make stages`
    if want("nuisances"):  # issue 20: a real camera's rolling shutter, blur, exposure steps, re-encode
        from benchmarks import nuisances as nb

        report["nuisances"] = nb.bench()
    if want("selfcal"):  # issue 27: the rig's self-calibration through the whole pipeline
        from benchmarks import selfcal as sb

        report["selfcal"] = sb.bench()
    if want("stereo_bias"):  # issue 27: what the VO's scale bias is made of
        from benchmarks import stereo_bias as stb

        report["stereo_bias"] = stb.bench()
    if want("selfcal_truth"):  # issue 27: what the self-calibrated yaw error is made of
        from benchmarks import selfcal_truth as stt

        report["selfcal_truth"] = stt.bench()
    if want("training"):
        from benchmarks import training as tb

        report["training"] = tb.bench()  # needs `make corpus`
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    lines: list[str] = []

    def say(line: str) -> None:  # printed, and kept for report.md
        print(line)
        lines.append(line)

    for r in (report.get("stereo_bias") or {}).get("rows", []):
        real, tr = r["real"], r["real"]["tracked"]
        say(f"stereo_bias {r['walk']} ({r['pixel_samples']}x{r['pixel_samples']} rays a pixel): VO scale "
            f"{real['scale_pct']:+.3f} % with its own matches, {r['truth']['scale_pct']:+.3f} % with the true disparities, "
            f"{r['truth_fit']['scale_pct']:+.3f} % with those of the rig rectify left (yaw {r['fit_yaw_deg']:+.4f} deg); "
            f"with truth + {report['stereo_bias']['noise_px']} px noise {r['noisy_cut_noisy']['scale_pct']:+.3f} ± "
            f"{r['noisy_cut_noisy']['scale_pct_std']:.3f} % cut on the noisy value, "
            f"{r['noisy_cut_true']['scale_pct']:+.3f} ± {r['noisy_cut_true']['scale_pct_std']:.3f} % cut on the true one")
        say(f"  tracked matches: {tr['off_pct']} % off by >= 0.3 px, the rest {tr['inlier_mean_px']:+.4f} ± "
            f"{tr['inlier_sd_px']:.3f} px, swinging {tr['fraction_swing_px']:.4f} px with the disparity's fraction; "
            f"self-calibrated scale {real['selfcal']['scale_pct']:+.3f} % (yaw error "
            f"{real['selfcal']['yaw_error_deg']:+.5f} deg, sigma {real['selfcal']['yaw_sigma_deg']:.5f}), with the "
            f"yaw held at the truth {real['selfcal_true_yaw']['scale_pct']:+.3f} %")
        for b in r["matches"]["bins"]:
            say(f"  matches at d {b['d_px'][0]:g}-{b['d_px'][1]:g} px: n {b['n']}, mean {b['mean_px']:+.3f} px, median "
                f"{b['median_px']:+.3f} px ({b['median_rel_pct']:+.2f} %), {b['over_half_px_pct']} % off by > 0.5 px")
    if report.get("selfcal"):
        from benchmarks.selfcal import lines as selfcal_lines

        for line in selfcal_lines(report["selfcal"]):
            say(line)
    if report.get("selfcal_truth"):
        from benchmarks.selfcal_truth import lines as truth_lines

        for line in truth_lines(report["selfcal_truth"]):
            say(line)
    if report.get("nuisances"):
        from benchmarks.nuisances import lines as nuisance_lines

        for line in nuisance_lines(report["nuisances"]):
            say(line)
    tr = report.get("training") or {}
    if tr.get("corpus"):
        c = tr["corpus"]
        lab = c.get("labels_vs_ground_truth", {})
        say(f"corpus: {c['videos']} walks, {c['hours_rendered']} h rendered, rows {c['rows']}; render "
            f"{c['render_s_per_video']} s/walk (~{c['render_s_total_est']} s), pipeline {c['pipeline_wall_s']} s; labels vs "
            f"ground truth: ATE {lab.get('ate_pct_mean')} % of the path (max {lab.get('ate_pct_max')}), |scale| "
            f"{lab.get('abs_scale_error_pct_mean')} % (max {lab.get('abs_scale_error_pct_max')})")
    if tr.get("speed"):
        sp = tr["speed"]
        for k, v in sp["training"].items():
            say(f"training ({k.replace('_', ' ')}): {v['train_samples_per_s']} samples/s, the step waited on the "
                f"loader {100 * v['data_wait_share']:.1f} % of the time")
        say("loader alone: " + ", ".join(f"{x['workers']} workers {x['samples_per_s']} samples/s" for x in sp["loader"]))
        inf = sp["inference"]
        say(f"inference {inf['image_size']}: {inf['ms_per_sample_batch1']} ms/sample at batch 1, "
            f"{inf.get('ms_per_sample_batch32')} at 32; peak {inf['peak_rss_mb']} MB")
    if tr.get("ablation"):
        from benchmarks.training import table_lines

        ab = tr["ablation"]
        say(f"ablation: {ab['steps']} steps x seeds {ab['seeds']}, on the {ab['split']} split (MAOE deg, mean ± std):")
        for line in table_lines(ab):
            say(line)
    if report.get("report"):
        r = report["report"]
        say(f"report: {r['report_s']} s for {r['clips']} clips = {100 * r['share_of_stage_time']:.1f} % of the run's "
            f"stage time ({r['stage_wall_s']} s); a re-run {r['rerun_s']} s, {r['rerun_built']} pages rebuilt")
        for v in r.get("view", []):
            say(f"view {v['clip']} ({v['clip_s']} s, {v['frames']} frames, {v['rows']} rows): {v['view_s']} s = "
                f"{100 * v['share']:.1f} % of its {v['pipeline_s']} s of pipeline time, {v['mb']} MB")
    for e in report.get("rectify_per_eye", []) + report.get("rectify_per_eye_yuv420p", []):
        say(f"rectify {e['eye']} -> {e['view']}: ours {e['ours_ms']} ms/eye, v360 {e['v360_ms']} ms "
              f"({e['speedup_vs_v360']}x), py360convert {e['py360convert_ms']} ms ({e['speedup_vs_py360convert']}x)")
    for e in report.get("rectify_per_eye_mesh", []):
        say(f"rectify {e['eye']} -> {e['view']}: map built in {e['map_build_s']} s once a clip (equirect "
            f"{e['equirect_map_build_s']} s), within {e['max_map_difference_px']} px of the equirect map; remap "
            f"{e['ours_ms']} ms/eye: {e['speedup_vs_v360']}x v360, {e['speedup_vs_py360convert']}x py360convert")
    for e in report.get("rectify_stage", []) + report.get("rectify_stage_real", []):
        codecs = ", ".join(f"{c} {v['rectify_s']} s = {v['ratio']}x" for c, v in e["by_codec"].items())
        tag = f" [{e['tag']}]" if "tag" in e else ""
        say(f"rectify stage on {e['source']}{tag} ({e['clip_s']} s): decode-only {e['decode_only_s']} s; {codecs}")
    if report.get("rectify_memory"):
        m = report["rectify_memory"]
        say(f"rectify memory: {m} (long/short {m['ratio_long_over_short']})")
    if report.get("rectify_memory_8k"):
        say(f"rectify memory at 8K: {report['rectify_memory_8k']}")
    for o in report.get("odometry", {}).get("clips", []):
        if o.get("method") == "colmap":
            say(f"odometry {o['clip']} (colmap fallback): {o['registered']}/{o['frames']} frames registered in "
                  f"{o['seconds']} s ({o['fps']} frames/s); ATE {o.get('ate_pct_of_length')}%, scale error "
                  f"{o.get('scale_error_pct')}%")
            continue
        say(f"odometry {o['clip']} (BA {'on' if o['bundle_adjustment'] else 'off'}): {o['vo_fps']} frames/s VO, "
              f"{o['with_decode_fps']} with decoding; ATE {o['ate_pct_of_length']}% of {o['path_length_m']:.1f} m, "
              f"scale error {o['scale_error_pct']}%, RPE {o['rpe_m_per_m']} m/m")
    for k, v in report.get("odometry", {}).get("summary", {}).items():
        say(f"odometry {k} over {v['clips']} clips: {v}")
    for c in report.get("shards_write", {}).get("clips", []):
        say(f"shard writing {c['clip']}: {c['rows']} rows, {c['rows_per_s']} rows/s, {c['mb_per_s']} MB/s, "
              f"time shares {c['time_share']}")
    if report.get("shards_read"):
        say(f"shard reading: {report['shards_read']}")
    if report.get("scale_out"):
        say(f"scale-out (odometry + shard on the sample): {report['scale_out']}")
    for v in report.get("policy", {}).get("variants", []):
        say(f"policy {v['preset']}: {v['train_samples_per_s']} training samples/s, {v['inference_ms_per_sample']} ms "
              f"per sample, peak RSS {v['peak_rss_mb']} MB (paper, A100: {report['policy']['paper']})")
    if report.get("synth_render"):
        r = report["synth_render"]
        say(f"synth: {r['ms_per_stereo_frame_1_process']} ms per 960x960 stereo frame; 10 s clip ~"
              f"{r['projected_10s_30fps_clip_s_2_processes']} s with 2 processes")
    if report.get("decode_and_probe"):
        d = report["decode_and_probe"]
        say(f"decode floor: {d['decode_fps']} fps on {d['video']}; probe = {d['probe_over_decode']}x a full decode")
    md = Path(args.out).with_suffix(".md")
    md.write_text("# `make bench` report\n\nGenerated from `" + Path(args.out).name + "` by `make bench`; "
                  "see benchmarks/README.md for what each figure means.\n\n" + "\n".join(f"- {x}" for x in lines) + "\n")
    print(f"report: {args.out} (and {md.name})")


if __name__ == "__main__":
    main()
