"""A metric street scene: ground with road, sidewalks and markings, facades with windows and
shop fronts, a side street, parked cars, poles, planters, and walking pedestrians.

World frame: x east, y north, z up (gravity), metres. The main street runs north along +y
between facades at x = -8 and x = +8; a side street branches east at y = ``side_y``. Every
solid is an axis-aligned box, so ray casting is a slab test; pedestrians are jointed boxes that walk.
Everything is generated from a seed, so a scene can be rebuilt exactly from its config.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import textures as tx

STREET_HALF = 8.0  # facade to street centre, main street
ROAD_HALF = 4.0  # kerb to centre
SIDE_HALF = 5.0  # side street: facade to centre
SIDE_ROAD_HALF = 3.0


@dataclass
class Box:
    lo: np.ndarray  # (3,)
    hi: np.ndarray  # (3,)
    side: str  # material of vertical faces
    top: str  # material of the top face
    facade: bool = False  # draw windows and shop fronts on vertical faces
    shop: str = ""  # poster material of the shop windows (facades)
    offset: float = 0.0  # texture offset (m) so repeated materials do not line up


@dataclass
class Pedestrian:
    """Walks along ``direction`` (unit, in x or y) from ``start`` at ``speed``, wrapping within
    ``span`` metres, as three boxes: legs, torso, head."""

    start: np.ndarray
    direction: np.ndarray
    speed: float
    span: float
    height: float
    shirt: str
    trousers: str
    phase: float

    def boxes(self, t: float) -> list[Box]:
        """The body at time ``t``: two swinging legs, torso, two swinging arms, head and hair.
        Person-like proportions and silhouette (legs apart, arms beside the torso), so that a
        real person detector (OpenCV's HOG) finds them as it would find people on a street."""
        s = (self.speed * t + self.phase) % self.span
        c = self.start + self.direction * s
        along_x = abs(self.direction[0]) > 0.5
        h = self.height
        gait = 2 * np.pi * self.speed / 1.4 * t + self.phase  # one stride (2 steps) per ~1.4 m
        bob = 0.02 * abs(np.sin(gait))
        swing = 0.13 * np.sin(gait)  # feet and hands forward/back along the walking direction
        sgn = float(np.sign(self.direction[0] if along_x else self.direction[1]))

        def box(along: float, across: float, hw_along: float, hw_across: float, z0: float, z1: float,
                mat: str) -> Box:
            a = np.array([along * sgn, across]) if along_x else np.array([across, along * sgn])
            half = np.array([hw_along, hw_across]) if along_x else np.array([hw_across, hw_along])
            lo = np.array([c[0] + a[0] - half[0], c[1] + a[1] - half[1], z0])
            hi = np.array([c[0] + a[0] + half[0], c[1] + a[1] + half[1], z1])
            return Box(lo, hi, mat, mat, offset=self.phase)

        hip, shoulder = 0.47 * h + bob, 0.81 * h + bob
        return [box(swing, -0.1, 0.07, 0.065, 0.0, hip, self.trousers),
                box(-swing, 0.1, 0.07, 0.065, 0.0, hip, self.trousers),
                box(0.0, 0.0, 0.12, 0.19, hip - 0.04, shoulder, self.shirt),
                box(-0.8 * swing, -0.245, 0.05, 0.05, hip + 0.02, shoulder - 0.01, self.shirt),
                box(0.8 * swing, 0.245, 0.05, 0.05, hip + 0.02, shoulder - 0.01, self.shirt),
                box(0.0, 0.0, 0.045, 0.05, shoulder, shoulder + 0.05, "skin"),
                box(0.0, 0.0, 0.1, 0.085, shoulder + 0.05, h - 0.02 + bob, "skin"),
                box(-0.02, 0.0, 0.1, 0.09, h - 0.07 + bob, h + bob, "hair")]


@dataclass
class GroundZone:
    """Axis-aligned ground rectangle with its own material (later zones win)."""

    lo: tuple[float, float]
    hi: tuple[float, float]
    material: str


@dataclass
class Scene:
    boxes: list[Box]
    pedestrians: list[Pedestrian]
    zones: list[GroundZone]
    side_y: float
    road_half: float = ROAD_HALF  # kerb to centre of the main street (the renderer's markings)
    side_road_half: float = SIDE_ROAD_HALF
    sun: np.ndarray = field(default_factory=lambda: _unit([0.45, -0.35, 0.82]))

    def boxes_at(self, t: float) -> list[Box]:
        return self.boxes + [b for p in self.pedestrians for b in p.boxes(t)]


def _unit(v: list[float]) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _buildings_along(rng: np.random.Generator, axis: int, a0: float, a1: float, face: float,
                     depth: float) -> list[Box]:
    """Buildings whose street face lies at ``face`` on the other axis, from a0 to a1 along ``axis``;
    ``depth`` is signed (away from the street)."""
    out = []
    a = a0
    while a < a1:
        length = float(rng.uniform(7, 18))
        b = min(a + length, a1)
        setback = float(rng.uniform(-0.25, 0.4))
        f0 = face + np.sign(depth) * setback
        f1 = face + depth
        lo, hi = np.zeros(3), np.zeros(3)
        lo[axis], hi[axis] = a, b
        other = 1 - axis
        lo[other], hi[other] = min(f0, f1), max(f0, f1)
        hi[2] = float(rng.uniform(8, 24))
        out.append(Box(lo, hi, str(rng.choice(tx.FACADES)), "concrete", facade=True,
                       shop=str(rng.choice(tx.POSTERS)), offset=float(rng.uniform(0, 50))))
        a = b
    return out


def build_scene(seed: int, side_y: float, length: float, side_length: float, pedestrians: int,
                walker_x: float, street_half: float = STREET_HALF) -> Scene:
    """Build the street. ``length``: main street extent north of y=0; ``side_length``: side street
    extent east of the main street; ``walker_x``: the walker's line (pedestrians keep clear);
    ``street_half``: facade to centre of the main street, whose road is half as wide."""
    rng = np.random.default_rng(seed)
    road_half = street_half / 2
    y0, y1 = -40.0, length
    sx1 = street_half + side_length
    boxes: list[Box] = []
    # main street facades (west side continuous, east side with the side street gap)
    boxes += _buildings_along(rng, 1, y0, y1, -street_half, -14.0)
    boxes += _buildings_along(rng, 1, y0, side_y - SIDE_HALF, street_half, 14.0)
    boxes += _buildings_along(rng, 1, side_y + SIDE_HALF, y1, street_half, 14.0)
    # side street facades (south and north), starting behind the corner blocks
    boxes += _buildings_along(rng, 0, street_half + 14.0, sx1, side_y - SIDE_HALF, -14.0)
    boxes += _buildings_along(rng, 0, street_half + 14.0, sx1, side_y + SIDE_HALF, 14.0)
    # closing buildings at the far ends
    boxes.append(Box(np.array([-40.0, y1, 0]), np.array([40.0, y1 + 15, 30]), "stone", "concrete", True, "poster_d", 3.0))
    boxes.append(Box(np.array([-40.0, y0 - 15, 0]), np.array([40.0, y0, 30]), "plaster", "concrete", True, "poster_a", 9.0))
    boxes.append(Box(np.array([sx1, side_y - 30, 0]), np.array([sx1 + 15, side_y + 30, 26]), "brick_yellow", "concrete", True, "poster_c", 5.0))

    # parked cars along the kerbs (body + cabin)
    def car(x: float, y: float, along_y: bool) -> list[Box]:
        L, W = rng.uniform(3.9, 4.6), rng.uniform(1.7, 1.9)
        hx, hy = (W / 2, L / 2) if along_y else (L / 2, W / 2)
        paint = str(rng.choice(tx.PAINTS))
        body = Box(np.array([x - hx, y - hy, 0.18]), np.array([x + hx, y + hy, 0.95]), paint, paint, offset=float(rng.uniform(0, 9)))
        cx, cy = (hx * 0.85, hy * 0.5) if along_y else (hx * 0.5, hy * 0.85)
        cabin = Box(np.array([x - cx, y - cy, 0.95]), np.array([x + cx, y + cy, 1.45]), "glass", paint)
        return [body, cabin]

    for y in np.arange(y0 + 6, y1 - 6, 11.0):
        if abs(y - side_y) > SIDE_HALF + 4:
            boxes += car(-road_half + 1.1, float(y + rng.uniform(-2, 2)), True)
        if rng.random() < 0.6 and abs(y - side_y) > SIDE_HALF + 4:
            boxes += car(road_half - 1.1, float(y + rng.uniform(-2, 2)), True)
    for x in np.arange(street_half + 8, sx1 - 6, 12.0):
        boxes += car(float(x + rng.uniform(-2, 2)), side_y + SIDE_ROAD_HALF - 1.0, False)

    # street furniture on the sidewalks: poles, planters, bins
    for y in np.arange(y0 + 3, y1, 9.0):
        for x in (-road_half - 0.5, road_half + 0.5):
            if abs(y - side_y) > SIDE_HALF + 1:
                boxes.append(Box(np.array([x - 0.07, y - 0.07, 0]), np.array([x + 0.07, y + 0.07, 4.5]), "metal", "metal"))
        if rng.random() < 0.5:
            x = -street_half + 0.9
            boxes.append(Box(np.array([x - 0.5, y + 2 - 0.5, 0]), np.array([x + 0.5, y + 2 + 0.5, 0.6]), "wood", "grass"))
    for x in np.arange(street_half + 4, sx1, 10.0):
        yy = side_y - SIDE_ROAD_HALF - 0.4
        boxes.append(Box(np.array([x - 0.07, yy - 0.07, 0]), np.array([x + 0.07, yy + 0.07, 4.5]), "metal", "metal"))

    # ground: sidewalks everywhere, asphalt roads, markings
    zones = [
        GroundZone((-200, -200), (400, 400), "paving"),
        GroundZone((-road_half, y0 - 20), (road_half, y1 + 20), "asphalt"),
        GroundZone((0, side_y - SIDE_ROAD_HALF), (sx1 + 20, side_y + SIDE_ROAD_HALF), "asphalt"),
    ]

    peds = []
    for _ in range(pedestrians):
        r = rng.random()
        if r < 0.55:  # along the main street sidewalks, both directions
            x = float(rng.choice([-7.0, -5.2, walker_x - 1.0, walker_x + 1.3]))
            d = np.array([0.0, 1.0 if rng.random() < 0.5 else -1.0, 0])
            start = np.array([x, y0 + 10 if d[1] > 0 else y1 - 10, 0])
            span = (y1 - y0) - 20
        elif r < 0.8:  # along the side street
            y = float(rng.choice([side_y - SIDE_HALF + 0.6, side_y + SIDE_HALF - 0.8, side_y + 1.0]))
            d = np.array([1.0 if rng.random() < 0.5 else -1.0, 0.0, 0])
            start = np.array([street_half + 2 if d[0] > 0 else sx1 - 5, y, 0])
            span = side_length - 8
        else:  # crossing the main street
            y = float(rng.uniform(y0 + 10, y1 - 10))
            d = np.array([1.0 if rng.random() < 0.5 else -1.0, 0.0, 0])
            start = np.array([-street_half + 1.0 if d[0] > 0 else road_half + 0.2, y, 0])
            span = street_half + road_half - 1.2
        peds.append(Pedestrian(start, d, float(rng.uniform(0.9, 1.6)), float(span), float(rng.uniform(1.55, 1.9)),
                               str(rng.choice(tx.CLOTHES)), str(rng.choice(tx.TROUSERS)),
                               float(rng.uniform(0, span))))
    return Scene(boxes, peds, zones, side_y, road_half=road_half)
