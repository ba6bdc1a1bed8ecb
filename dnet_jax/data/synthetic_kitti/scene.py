"""The scene of one drive: road, kerbs, sidewalks and verges; façades, fences and gaps along both
sides with a taller backdrop behind; parked and stopped cars (body and glass cabin boxes), poles;
in a jam drive a truck and a van driving just ahead; sun, sky and clouds."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from dnet_jax.data.synthetic_kitti.rig import RIG_MIN_SPEED
from dnet_jax.data.synthetic_kitti.textures import (
    Texture,
    facade_texture,
    fence_texture,
    ground_texture,
    noise_texture,
    palette,
    spectral_noise,
)

SKY, GROUND, WALL, BOX = 0, 1, 2, 3
BODY, GLASS, POLE, DARK = 0, 1, 2, 3  # box materials
FACADE, FENCE, BACKDROP = 0, 1, 2  # wall kinds
VEHICLE_KINDS = ("car", "truck", "van")
# How far from a traffic lane's centre (|x| = lane_x) its vehicles reach: the jam's truck 1.275 m
# (half its widest), the opposite lane's stopped cars 0.3 + 0.95 m (their offset and half-width).
LANE_REACH = 1.3


@dataclass
class Walls:
    """Vertical planes x = const facing the road, cut into segments along z."""

    x: np.ndarray  # (P,)
    side: np.ndarray  # (P,) −1 left, +1 right
    bounds: list[np.ndarray]  # per plane (n+1,) z boundaries
    seg_start: np.ndarray  # (P,) first global segment id of each plane
    heights: np.ndarray  # (S,) per global segment
    kinds: np.ndarray  # (S,)
    tints: np.ndarray  # (S, 3)
    offsets: np.ndarray  # (S,) texture offset along z
    textures: list[int]  # (S,) texture index


@dataclass
class Boxes:
    lo: np.ndarray  # (N, 3)
    hi: np.ndarray  # (N, 3)
    inst: np.ndarray  # (N,) vehicle instance id, 0 = none
    albedo: np.ndarray  # (N, 3)
    mat: np.ndarray  # (N,)

    @staticmethod
    def concat(parts: Sequence["Boxes"]) -> "Boxes":
        return Boxes(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("lo", "hi", "inst", "albedo", "mat")
            )
        )


@dataclass
class Scene:
    road_half: float
    sidewalk: float
    ground_half: float
    walls: Walls
    boxes: Boxes
    ground_tex: Texture
    wall_tex: list[Texture]
    box_tex: Texture
    sun: np.ndarray
    ambient: float
    sun_colour: np.ndarray
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    clouds: np.ndarray
    jam: dict | None
    instances: list[dict] = field(default_factory=list)
    grade: tuple[float, float] | None = None  # (z_b, g) of ``ground_y``; None: a level road

    def ground_y(self, z: np.ndarray) -> np.ndarray:
        """The road's world height at ``z`` (y down): y_g(z) = −g · max(0, z − z_b), level up
        to the break z_b, then a grade g (g > 0 climbs). Same shape as ``z``."""
        z = np.asarray(z, dtype=np.float64)
        if self.grade is None:
            return np.zeros_like(z)
        z_b, g = self.grade
        return -g * np.maximum(0.0, z - z_b)

    def on_ground(self, boxes: Boxes) -> Boxes:
        """``boxes`` raised (or lowered) by ``ground_y`` at their centre z, so that they stand
        on the road (axis-aligned: on a grade a box's ends float or sink by g · length / 2)."""
        if self.grade is None or len(boxes.lo) == 0:
            return boxes
        dy = self.ground_y(0.5 * (boxes.lo[:, 2] + boxes.hi[:, 2]))[:, None] * np.array([0, 1, 0])
        return Boxes(boxes.lo + dy, boxes.hi + dy, boxes.inst, boxes.albedo, boxes.mat)

    def dynamic_boxes(self, rig_z: float, frame: int) -> Boxes | None:
        """The jam's truck and van at this frame (they drive ahead of the camera)."""
        if self.jam is None:
            return None
        j = self.jam
        gap = jam_gap(j, frame)
        parts = []
        for v, g in ((j["truck"], gap), (j["van"], gap * j["van_ratio"] + 1.0)):
            z0 = rig_z + g
            lo = v["lo"] + np.array([0, 0, z0])
            hi = v["hi"] + np.array([0, 0, z0])
            parts.append(Boxes(lo, hi, v["inst"], v["albedo"], v["mat"]))
        return self.on_ground(Boxes.concat(parts))


# The jam's truck: its rear's distance ahead of the camera (metres). Closest: the ego car's bonnet
# (a roof camera sits ~1.5-2 m behind the bumper) and a queue's gap of 1-3 m, as near as KITTI's
# nearest objects; nearer is also below a Monodepth2 depth range's floor (min_depth 0.1 units,
# ~3 m at a median scale of ~30 m a unit). Farthest: the queue opening up.
JAM_GAP_MIN = (3.0, 4.5)
JAM_GAP_MAX = (14.0, 24.0)
# The fastest the gap closes, as a fraction of the rig's slowest speed: < 1, so that the truck
# and the van never drive backwards (a jam's traffic slows, stops and pulls away).
JAM_CLOSING = (0.5, 0.95)
_MAX_SLOPE = float(np.sqrt(2.0 / np.e))  # max |d/dx (1 - exp(-x^2))|


def jam_gap(jam: dict, frame: float) -> float:
    """The truck's gap at ``frame``: g(f) = g_min + (g_max - g_min) (1 - exp(-((f - c) / w)^2)),
    closest at frame c; the van's is ``ratio · g + 1``."""
    x = (frame - jam["centre"]) / jam["width"]
    return jam["gap_min"] + (jam["gap_max"] - jam["gap_min"]) * (1 - np.exp(-(x**2)))


def jam_timing(rng: np.random.Generator, jam: dict, frames: int) -> None:
    """Sets the jam's closest frame c (35-65 % of the drive) and its width w so that the gap
    closes at most at ``JAM_CLOSING`` of the rig's slowest speed, for the truck and for the van
    (whose gap changes ``van_ratio`` times as fast): |dg/df| <= (g_max - g_min) sqrt(2/e) / w."""
    jam["centre"] = float(rng.uniform(0.35, 0.65) * (frames - 1))
    rate = rng.uniform(*JAM_CLOSING) * RIG_MIN_SPEED
    fastest = (jam["gap_max"] - jam["gap_min"]) * _MAX_SLOPE * max(1.0, jam["van_ratio"])
    jam["width"] = float(fastest / rate)


def _car(
    rng, x_centre: float, z0: float, inst: int, length=None, width=None, facing=1
) -> tuple[Boxes, float]:
    L = length or rng.uniform(3.8, 4.8)
    W = width or rng.uniform(1.65, 1.9)
    body_top = rng.uniform(0.95, 1.15)
    cab_top = body_top + rng.uniform(0.4, 0.55)
    colour = palette(
        rng,
        rng.choice(
            [
                [0.7, 0.1, 0.1],
                [0.1, 0.2, 0.6],
                [0.8, 0.8, 0.8],
                [0.15, 0.15, 0.15],
                [0.5, 0.5, 0.55],
                [0.1, 0.45, 0.2],
                [0.85, 0.7, 0.2],
            ]
        ),
        0.08,
    )
    cab_front = rng.uniform(0.8, 1.2)
    cab_back = rng.uniform(0.6, 1.0)
    lo = np.array(
        [[x_centre - W / 2, -body_top, z0], [x_centre - W / 2 + 0.1, -cab_top, z0 + cab_back]]
    )
    hi = np.array(
        [
            [x_centre + W / 2, -0.12, z0 + L],
            [x_centre + W / 2 - 0.1, -body_top + 0.01, z0 + L - cab_front],
        ]
    )
    if facing < 0:
        lo[1, 2], hi[1, 2] = z0 + cab_front, z0 + L - cab_back
    return Boxes(
        lo, hi, np.array([inst, inst]), np.stack([colour, colour]), np.array([BODY, GLASS])
    ), L


def _truck(rng, x_centre: float, z0: float, inst: int) -> dict:
    """A box truck, its rear at z0: the cargo box (y from −h to −0.45) over a dark chassis
    (width 2.4–2.55, height 3.4–3.9, length 7–10 m). Arrays of :class:`Boxes` fields."""
    tw, th, tl = rng.uniform(2.4, 2.55), rng.uniform(3.4, 3.9), rng.uniform(7, 10)
    tcol = palette(rng, [0.75, 0.75, 0.72], 0.2)
    x = x_centre
    return dict(
        lo=np.array([[x - tw / 2, -th, z0], [x - tw / 2 + 0.15, -0.45, z0 + 0.3]]),
        hi=np.array([[x + tw / 2, -0.45, z0 + tl], [x + tw / 2 - 0.15, 0.0, z0 + tl - 0.5]]),
        inst=np.array([inst, inst]),
        albedo=np.stack([tcol, np.full(3, 0.08, np.float32)]),
        mat=np.array([BODY, DARK]),
    )


def _van(rng, x_centre: float, z0: float, inst: int) -> dict:
    """A van, one box from z0 (width 1.9–2.1, height 2.3–2.8, length 4.8–6 m)."""
    vw, vh, vl = rng.uniform(1.9, 2.1), rng.uniform(2.3, 2.8), rng.uniform(4.8, 6)
    vcol = palette(rng, [0.8, 0.8, 0.85], 0.15)
    return dict(
        lo=np.array([[x_centre - vw / 2, -vh, z0]]),
        hi=np.array([[x_centre + vw / 2, -0.15, z0 + vl]]),
        inst=np.array([inst]),
        albedo=vcol[None],
        mat=np.array([BODY]),
    )


def parked_trucks(
    rng: np.random.Generator,
    taken: dict[int, list[tuple[float, float]]],
    z_from: float,
    z_to: float,
    road_half: float,
    share: float,
    first_id: int,
    lane_clear: float = 0.0,
) -> tuple[list[dict], list[dict]]:
    """Trucks and vans parked along both kerbs, in the gaps the parked cars leave: each gap of
    a kerb (``taken[side]``: the (z_start, z_end) of its cars) is walked from its start, and at
    every place with room for the vehicle and 1 m to either side a truck or a van (1:1) parks
    with probability ``share``, its outer side 5-15 cm from the kerb (on the right kerb the rig
    comes up behind it and sees its rear as it sees the jam's truck's). One whose inner side
    would come nearer the road's centre than ``lane_clear`` (|x|: the traffic lanes' reach) is
    left out, its place kept empty. Returns (box dicts, instance records) with ids from
    ``first_id``."""
    boxes, records = [], []
    inst = first_id
    for side in (-1, 1):
        edges = sorted(taken.get(side, []))
        gaps = zip([z_from] + [e for _, e in edges], [s for s, _ in edges] + [z_to])
        for g0, g1 in gaps:
            z = g0 + 1.0
            while z < g1:
                kind = "truck" if rng.random() < 0.5 else "van"
                if rng.random() >= share:
                    z += rng.uniform(4.0, 12.0)
                    continue
                make, half_w = (_truck, 1.25) if kind == "truck" else (_van, 1.0)
                box = make(rng, side * (road_half - 0.1 - half_w), z, inst)
                if box["hi"][:, 2].max() + 1.0 > g1:
                    break
                inner = min(np.abs(box["lo"][:, 0]).min(), np.abs(box["hi"][:, 0]).min())
                if inner >= lane_clear:
                    boxes.append(box)
                    records.append({"id": inst, "kind": kind, "parked": True})
                    inst += 1
                z = box["hi"][:, 2].max() + 1.0 + rng.uniform(0.8, 3.0)
    return boxes, records


def _segments(
    rng, z_from, z_to, kinds_p, length_range, height_range
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bounds, kinds, heights = [z_from], [], []
    while bounds[-1] < z_to:
        kind = rng.choice(len(kinds_p), p=kinds_p)
        bounds.append(bounds[-1] + rng.uniform(*length_range[kind]))
        kinds.append(kind)
        heights.append(rng.uniform(*height_range[kind]))
    return np.array(bounds), np.array(kinds), np.array(heights)


def make_scene(
    rng: np.random.Generator,
    z_from: float,
    z_to: float,
    jam: bool,
    lane_x: float,
    road_half: float,
    truck_share: float = 0.0,
    truck_rng: np.random.Generator | None = None,
) -> Scene:
    """The scene, drawn from ``rng``; with ``truck_share`` > 0 also trucks and vans parked in the
    parked cars' gaps (:func:`parked_trucks`), drawn from ``truck_rng`` so that everything
    else is drawn as without them."""
    sidewalk = rng.uniform(1.8, 3.5)
    wall_x = road_half + sidewalk
    back_off = rng.uniform(8.0, 18.0)
    ground_half = wall_x + back_off + 2.0
    # walls: kinds 0 facade, 1 fence, 2 gap (height 0)
    wall_tex = [
        facade_texture(rng),
        facade_texture(rng),
        fence_texture(rng),
        facade_texture(rng, haze=0.35),
    ]
    xs, sides, bounds, seg_start = [], [], [], []
    heights, kinds, tints, offsets, texs = [], [], [], [], []
    for side in (-1, 1):
        for layer in (0, 1):
            if layer == 0:
                p = np.array([0.65, 0.2, 0.15]) if rng.random() < 0.7 else np.array([0.2, 0.6, 0.2])
                b, k, h = _segments(
                    rng, z_from, z_to, p, [(8, 30), (6, 25), (4, 12)], [(5, 18), (1.2, 2.2), (0, 0)]
                )
                x = side * wall_x
            else:
                b, k, h = _segments(
                    rng,
                    z_from,
                    z_to,
                    np.array([0.85, 0.0, 0.15]),
                    [(10, 40), (1, 2), (5, 15)],
                    [(10, 24), (0, 0), (0, 0)],
                )
                x = side * (wall_x + back_off)
            seg_start.append(len(heights))
            xs.append(x)
            sides.append(side)
            bounds.append(b)
            for kk, hh in zip(k, h):
                heights.append(0.0 if kk == 2 else hh)
                kinds.append(BACKDROP if layer else (FENCE if kk == 1 else FACADE))
                tints.append(rng.uniform(0.75, 1.25, 3) * rng.uniform(0.85, 1.15))
                offsets.append(rng.uniform(0, 48))
                texs.append(3 if layer else (2 if kk == 1 else (0 if side < 0 else 1)))
    walls = Walls(
        np.array(xs),
        np.array(sides),
        bounds,
        np.array(seg_start),
        np.array(heights),
        np.array(kinds),
        np.array(tints, dtype=np.float32),
        np.array(offsets),
        texs,
    )

    parts, instances = [], []
    inst = 0
    taken: dict[int, list[tuple[float, float]]] = {-1: [], 1: []}
    for side in (-1, 1):  # parked cars along both kerbs, density varying per drive and side
        density = rng.uniform(0.1, 0.75)
        z = z_from + rng.uniform(0, 6)
        while z < z_to:
            if rng.random() < density:
                inst += 1
                box, L = _car(rng, side * (road_half - 1.15), z, inst, facing=side)
                parts.append(box)
                instances.append({"id": inst, "kind": "car", "parked": True})
                taken[side].append((z, z + L))
                z += L + rng.uniform(0.8, 3.0)
            else:
                z += rng.uniform(3.0, 12.0)
    z = z_from + rng.uniform(10, 30)  # stopped cars in the opposite lane
    while z < z_to:
        inst += 1
        box, L = _car(rng, -lane_x + rng.uniform(-0.3, 0.3), z, inst, facing=-1)
        parts.append(box)
        instances.append({"id": inst, "kind": "car", "parked": False})
        z += L + rng.uniform(15, 45)
    z = z_from + rng.uniform(0, 10)  # poles on the sidewalks
    pole = []
    while z < z_to:
        for side in (-1, 1):
            if rng.random() < 0.7:
                x = side * (road_half + 0.5)
                h = rng.uniform(3.5, 7.0)
                pole.append(([x - 0.09, -h, z - 0.09], [x + 0.09, 0.0, z + 0.09]))
        z += rng.uniform(12, 30)
    if pole:
        lo, hi = (np.array(v, dtype=np.float64) for v in zip(*pole))
        grey = palette(rng, [0.45, 0.45, 0.47], 0.1)
        parts.append(
            Boxes(
                lo,
                hi,
                np.zeros(len(lo), np.int64),
                np.tile(grey, (len(lo), 1)),
                np.full(len(lo), POLE),
            )
        )
    boxes = (
        Boxes.concat(parts)
        if parts
        else Boxes(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
        )
    )

    jam_spec = None
    if jam:
        t_id, v_id = inst + 1, inst + 2
        instances += [
            {"id": t_id, "kind": "truck", "parked": False},
            {"id": v_id, "kind": "van", "parked": False},
        ]
        truck = _truck(rng, lane_x, 0.0, t_id)
        van = _van(rng, -lane_x, 0.0, v_id)
        jam_spec = dict(
            truck=truck,
            van=van,
            gap_min=rng.uniform(*JAM_GAP_MIN),
            gap_max=rng.uniform(*JAM_GAP_MAX),
            centre=None,
            width=None,
            van_ratio=rng.uniform(0.8, 1.1),
        )
    if truck_share > 0:
        first = max([i["id"] for i in instances], default=0) + 1
        clear = lane_x + LANE_REACH
        extra, records = parked_trucks(
            truck_rng, taken, z_from, z_to, road_half, truck_share, first, clear
        )
        if extra:
            boxes = Boxes.concat([boxes, *(Boxes(**d) for d in extra)])
            instances += records

    sun_el, sun_az = np.deg2rad(rng.uniform(25, 65)), rng.uniform(-np.pi, np.pi)
    sun = np.array(
        [np.cos(sun_el) * np.sin(sun_az), -np.sin(sun_el), np.cos(sun_el) * np.cos(sun_az)]
    )
    clouds = np.clip(spectral_noise(rng, 128, 512, 3.0) * 0.6 + rng.uniform(-0.8, 0.2), 0, 1)
    return Scene(
        road_half=road_half,
        sidewalk=sidewalk,
        ground_half=ground_half,
        walls=walls,
        boxes=boxes,
        ground_tex=ground_texture(rng, road_half, sidewalk, ground_half),
        wall_tex=wall_tex,
        box_tex=noise_texture(rng),
        sun=sun,
        ambient=float(rng.uniform(0.45, 0.6)),
        sun_colour=rng.uniform(0.95, 1.1, 3).astype(np.float32),
        sky_horizon=palette(rng, [0.78, 0.84, 0.92], 0.06),
        sky_zenith=palette(rng, [0.35, 0.55, 0.85], 0.08),
        clouds=clouds.astype(np.float32),
        jam=jam_spec,
        instances=instances,
    )
