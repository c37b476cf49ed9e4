"""Label geometry on hand-made trajectories, where every number is known exactly."""

import math

import numpy as np
import pytest

from stereourban.dataset.labels import (ArrivalRule, Trajectory, choose_label_frames, draw_target, estimate_up,
                                        make_label, row_seed, trajectory_tags)
from stereourban.dataset.people import people_tags

UP = np.array([0.0, 0.0, 1.0])  # world z up


def camera(heading_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """OpenCV camera rotation (columns: right, down, forward) looking along compass heading
    (0 = +y north, 90 = +x east), pitched down by ``pitch_deg``."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    fwd = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), -math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def walk(points, headings, times, pitch=0.0):
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    poses[:, :3, 3] = points
    for i, h in enumerate(headings):
        poses[i, :3, :3] = camera(h, pitch)
    return Trajectory(np.asarray(times, float), poses)


RULE = ArrivalRule(arrived_steps=(6, 11), far_steps=(11, 50))
rng = np.random.default_rng(0)


def label(traj, t, past_times, **kw):
    return make_label(traj, UP, t, np.asarray(past_times, float), 1.0, 5, RULE, np.random.default_rng(1), **kw)


def test_straight_line_is_exact_and_lies_on_plus_y():
    t = np.arange(0, 30.01, 0.1)
    traj = walk(np.stack([np.zeros_like(t), 1.2 * t, np.full_like(t, 1.6)], 1), np.zeros_like(t), t)
    lab = label(traj, 4.0, [0, 1, 2, 3, 4])
    assert np.allclose(lab.past_xy, [[0, -4.8], [0, -3.6], [0, -2.4], [0, -1.2], [0, 0]], atol=1e-9)
    assert np.allclose(lab.future_xy, [[0, 1.2 * k] for k in range(1, 6)], atol=1e-9)
    assert lab.target_xy[0] == pytest.approx(0) and lab.target_xy[1] == pytest.approx(1.2 * lab.target_step)
    assert lab.tags == []  # straight: no turn, no detour


def test_waypoints_are_interpolated_at_the_exact_label_time_not_the_nearest_frame():
    # 29.97 fps frames with jitter: no frame sits at t + 1 s, the waypoint still is v * 1 s ahead
    t = np.cumsum(np.full(900, 1 / 29.97)) + np.random.default_rng(3).uniform(-0.004, 0.004, 900)
    t.sort()
    traj = walk(np.stack([np.zeros_like(t), 1.5 * t, np.zeros_like(t)], 1), np.zeros_like(t), t)
    now = t[200]
    lab = make_label(traj, UP, now, np.array([now]), 1.0, 5, RULE, rng)
    assert np.allclose(lab.future_xy[:, 1], 1.5 * np.arange(1, 6), atol=1e-9)


def test_ninety_degree_turn_points_right_and_is_tagged():
    # north to (0, 6) at t = 5, then east; the camera turns with the walker
    t = np.arange(0, 25.01, 0.5)
    pts = np.array([[0, 1.2 * s, 1.6] if s <= 5 else [1.2 * (s - 5), 6.0, 1.6] for s in t])
    heads = np.where(t <= 5, 0.0, 90.0)
    traj = walk(pts, heads, t)
    lab = label(traj, 5.0, [1, 2, 3, 4, 5])
    assert np.allclose(lab.future_xy, [[1.2 * k, 0] for k in range(1, 6)], atol=1e-9)
    assert np.allclose(lab.past_xy[:, 0], 0, atol=1e-9) and np.allclose(lab.past_xy[0], [0, -4.8])
    assert "turn" in lab.tags


def test_standing_still_gives_zeros_and_no_direction_tags():
    t = np.arange(0, 30.01, 0.1)
    traj = walk(np.tile([2.0, 3.0, 1.6], (len(t), 1)), 40 * np.sin(t), t)  # looking around
    lab = label(traj, 4.0, [0, 1, 2, 3, 4])
    assert np.allclose(lab.past_xy, 0) and np.allclose(lab.future_xy, 0) and np.allclose(lab.target_xy, 0)
    assert lab.tags == []


def test_reversal_goes_behind_and_is_a_turn():
    t = np.arange(0, 30.01, 0.1)
    y = np.where(t <= 6, 1.2 * t, 7.2 - 1.2 * (t - 6))
    traj = walk(np.stack([np.zeros_like(t), y, np.zeros_like(t)], 1), np.zeros_like(t), t)  # walks backwards
    lab = label(traj, 6.0, [2, 3, 4, 5, 6])
    assert np.allclose(lab.future_xy, [[0, -1.2 * k] for k in range(1, 6)], atol=1e-9)
    assert "turn" in lab.tags


def test_up_estimate_removes_camera_pitch_along_the_walk():
    t = np.arange(0, 20.01, 0.1)
    pts = np.stack([0.3 * np.sin(0.5 * t), 1.3 * t, 1.6 + 0.03 * np.sin(11 * t)], 1)  # sway and bob
    traj = walk(pts, np.zeros_like(t), t, pitch=15.0)  # looking 15 degrees down at the pavement
    auto, cam = estimate_up(traj, "auto"), estimate_up(traj, "camera")
    assert math.degrees(math.acos(auto @ UP)) < 0.5
    assert math.degrees(math.acos(cam @ UP)) == pytest.approx(15.0, abs=0.01)
    # and the labels come out in the level plane: 1.3 m per second straight ahead
    lab = make_label(traj, auto, 5.0, np.array([5.0]), 1.0, 5, RULE, rng)
    assert np.allclose(lab.future_xy[:, 1], 1.3 * np.arange(1, 6), atol=0.02)


def test_time_rule_draws_targets_as_the_reference_code():
    future = np.stack([np.zeros(50), np.arange(1, 51) * 1.2], 1)
    draws = [draw_target(RULE, future, np.random.default_rng(i)) for i in range(4000)]
    arrived = [k for k, a in draws if a]
    far = [k for k, a in draws if not a]
    assert len(arrived) / len(draws) == pytest.approx(0.3, abs=0.03)
    assert min(arrived) == 6 and max(arrived) == 11 and min(far) == 11 and max(far) == 50
    # the data caps the far range: 20 steps of future, targets at most 20 ahead
    assert max(draw_target(RULE, future[:20], np.random.default_rng(i))[0] for i in range(500)) == 20


def test_distance_rule_labels_arrival_within_r_in_k_steps():
    rule = ArrivalRule(arrival="distance", arrive_radius_m=5.0, arrive_within=5, target_steps=(1, 50))
    future = np.stack([np.zeros(50), np.arange(1, 51) * 1.2], 1)
    for i in range(300):
        k, arrived = draw_target(rule, future, np.random.default_rng(i))
        # the 5th waypoint is at 6 m: a target up to 11 m ahead (step 9) is within 5 m of it
        assert arrived == (1.2 * k - 6.0 <= 5.0)


def test_detour_and_turn_thresholds():
    assert trajectory_tags(np.array([[0, 1], [0, 2], [0, 3], [0, 4], [0, 5.0]]), np.array([5.0, 0]), 5) == ["detour"]
    assert trajectory_tags(np.array([[0, 1], [0, 2], [0, 3], [0, 4], [2.5, 4.5]]), np.array([2.5, 4.5]), 5) == ["turn"]
    assert trajectory_tags(np.zeros((5, 2)) + [0, 0.1], np.array([9.0, 0]), 5) == []  # under 1 m: no direction


def test_rows_need_their_whole_context_and_future_inside_the_segment():
    t = np.round(np.arange(0, 20.0001, 0.1), 6)
    rows = choose_label_frames(t, 0.0, 20.0, context=5, step_s=1.0, stride_s=1.0, future_steps=11)
    cur = [t[i] for i, _ in rows]
    assert cur[0] == pytest.approx(4.0) and cur[-1] == pytest.approx(9.0) and len(rows) == 6
    i, ctx = rows[0]
    assert np.allclose(t[ctx], [0, 1, 2, 3, 4]) and ctx[-1] == i


def test_row_seeds_are_reproducible_and_distinct():
    a = row_seed(0, "walk-c000", 30).random()
    assert a == row_seed(0, "walk-c000", 30).random() and a != row_seed(0, "walk-c000", 31).random()


def test_people_tags_scale_with_the_image():
    big = np.array([[0, 0, 150, 300.0]])  # 45000 px^2: near at 640x360
    assert people_tags(big, 640, 360) == ["proximity"]
    assert people_tags(big, 1280, 720) == []  # at 4x the area it is a person further away
    assert people_tags(np.tile([0, 0, 10, 20.0], (6, 1)), 640, 360) == ["crowd"]
    assert people_tags(np.tile([0, 0, 10, 20.0], (5, 1)), 640, 360) == []
