"""Tracks held to their first patch (odometry/anchor.py) against chained frame-to-frame LK, on a
textured wall the camera walks toward: the truth is the zoom's own map."""

import cv2
import numpy as np
import pytest

from stereourban.odometry.anchor import Anchors
from stereourban.video.image import track_lk

W, H = 640, 480
FOE = np.array([300.0, 200.0])  # the focus of expansion
ZOOM = 1.03  # a frame's magnification: a wall 3 m ahead at 1 m/s and 10 Hz


@pytest.fixture(scope="module")
def walk():
    """Frames of a noisy texture magnified 3 % a frame about FOE, its corners near FOE."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.random((2 * H, 2 * W)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)

    def frame(s, gain=1.0):
        M = np.array([[s, 0, (1 - s) * FOE[0] + W / 2], [0, s, (1 - s) * FOE[1] + H / 2]])
        big = cv2.warpAffine(tex, M, (2 * W, 2 * H), flags=cv2.INTER_CUBIC)[H // 2:H // 2 + H, W // 2:W // 2 + W]
        return np.clip(gain * big + rng.normal(0, 1.0, (H, W)), 0, 255).astype(np.uint8)

    frames = [frame(ZOOM**k) for k in range(16)]
    p0 = cv2.goodFeaturesToTrack(frames[0], 300, 0.01, 10, blockSize=7).reshape(-1, 2)
    p0 = p0[(np.abs(p0 - FOE) < 120).all(1)]
    return frames, p0, frame


def _follow(frames, p0, anchored: bool):
    """Each frame's positions: chained LK (from the zoom's prediction), then (``anchored``) the warp
    to the first patch. Returns the last positions and how many held to their first patch."""
    uv, anchors, held = p0.astype(np.float32), Anchors.of(frames[0], p0), len(p0)
    for prev, img in zip(frames[:-1], frames[1:]):
        uv = track_lk(prev, img, uv, guess=FOE + ZOOM * (uv - FOE), levels=2, win=15)[0]
        if anchored:
            uv, anchors, held = anchors.refine(img, uv)
    return uv, held


def test_a_track_held_to_its_first_patch_does_not_slide_as_the_patch_grows(walk):
    frames, p0, _ = walk
    true = FOE + ZOOM ** (len(frames) - 1) * (p0 - FOE)  # 1.56 times the first frame's size
    chained = np.linalg.norm(_follow(frames, p0, False)[0] - true, axis=1)
    held_uv, held = _follow(frames, p0, True)
    anchored = np.linalg.norm(held_uv - true, axis=1)
    assert len(p0) > 40
    # chained LK leans toward where each window's texture is, a little more every frame
    assert np.median(chained) > 0.5
    assert held == len(p0)
    assert np.median(anchored) < 0.05 and np.percentile(anchored, 90) < 0.1


def test_an_exposure_step_keeps_the_track_and_a_changed_surface_starts_it_again(walk):
    frames, p0, frame = walk
    uv1 = FOE + ZOOM * (p0 - FOE)
    anchors = Anchors.of(frames[0], p0)
    # 30 % brighter: the patches are compared with their gain and offset taken out. From a start
    # 0.4 px off and a warp 3 % off, a frame's two steps take a track within a tenth of a pixel
    got, _, held = anchors.refine(frame(ZOOM, gain=1.3), uv1 + 0.3)
    assert held == len(p0)
    err = np.linalg.norm(got - uv1, axis=1)
    assert np.median(err) < 0.06 and err.max() < 0.4
    # another surface where the tracks are (an occluder): nothing matches the first patches, the
    # tracks keep their chained positions and their new first patches are this frame's
    other = np.random.default_rng(9).integers(0, 255, (H, W)).astype(np.uint8)
    got, again, held = anchors.refine(other, uv1)
    assert held == 0
    np.testing.assert_allclose(got, uv1, atol=1e-4)
    np.testing.assert_allclose(again.warp, np.broadcast_to(np.eye(2), (len(p0), 2, 2)))
    assert not np.allclose(again.patch, anchors.patch)


def test_lk_without_its_backward_pass_gives_the_same_matches_and_checks_none(walk):
    # (the self-calibration's own stereo matches skip the check: each must agree with the VO's
    # checked match within a pixel anyway, and the backward pass is half of LK's time)
    frames, p0, _ = walk
    guess = FOE + ZOOM * (p0 - FOE)
    checked, ok = track_lk(frames[0], frames[1], p0, guess=guess, levels=2, win=15)
    plain, ok_plain = track_lk(frames[0], frames[1], p0, guess=guess, levels=2, win=15, fb_px=None)
    np.testing.assert_array_equal(plain, checked)
    assert ok.all() and ok_plain.all()
    blank = frames[1].copy()
    blank[:, :300] = 128  # half the tracks lose their texture: only the backward pass refuses them
    ok_checked = track_lk(frames[0], blank, p0, guess=guess, levels=2, win=15)[1]
    ok_plain = track_lk(frames[0], blank, p0, guess=guess, levels=2, win=15, fb_px=None)[1]
    assert ok_checked.sum() < len(p0) * 0.8 and ok_plain.sum() > ok_checked.sum(), (ok_checked.sum(), ok_plain.sum())
