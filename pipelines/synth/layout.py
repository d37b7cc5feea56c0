"""Placing a scene: cross streets and crossings, annotated objects, distractors and static structures.

Every candidate is checked against everything placed before it (and the ego) with oriented-rectangle
overlap tests at poses ``CHECK_DT`` apart over the whole scene, split by height bands, so nothing ever
interpenetrates; structures must also stand on the verge of the ground raster, sidewalk things on the
sidewalk and parked vehicles next to a kerb. Positions are chosen along the road as (s, d): centreline
distance and lateral offset (left positive; the ego drives on the right, d < 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipelines.core.config import SynthConfig
from pipelines.core.vocabulary import CLASS_RANGE, DETECTION_CLASSES
from pipelines.synth import ground
from pipelines.synth.road import EXTEND, KEYFRAME_DT, LEAD_IN, CrossSection, Path, Route, Turn, scene_rng
from pipelines.synth.shapes import SIZE_PRIOR, SIZE_VARIATION

CHECK_DT = 0.1                  # s between the poses compared when placing movers without collisions
MARGIN = 70.0                   # ground raster margin around the visited road (m)
EGO_BOX = (-1.0, 3.8, 1.0, 1.6)  # ego body in its own frame: x from, x to, half width, height (m)
LIDAR_X = 0.94                  # LIDAR_TOP ahead of the ego origin (m, rig file)

@dataclass
class Thing:
    """A placed object or structure; movers follow a path at constant speed (clamped at its ends)."""

    template: str                 # key of shapes.TEMPLATES
    category: str                 # nuScenes category, "" for an unannotated structure
    size: np.ndarray              # (w, l, h) metres
    role: str                     # moving | stopped | parked | standing | sitting | static | structure
    xy: np.ndarray                # static position (global)
    yaw: float = 0.0
    path: Path | None = None
    start: float = 0.0            # distance along the path at t = 0
    speed: float = 0.0
    rider: bool = False
    records: list = field(default_factory=list)   # (z0, z1, lo_xy, hi_xy) footprints used for placement

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Times ``[T]`` -> box-centre xy ``[T, 2]`` and heading ``[T]``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.path is None:
            return np.broadcast_to(self.xy, t.shape + (2,)), np.full(t.shape, self.yaw)
        return self.path.at(self.start + self.speed * t)


# Relative frequency of the extra (non-anchor) objects per class.
CLASS_WEIGHT = {"car": 0.3, "truck": 0.07, "bus": 0.04, "trailer": 0.03, "construction_vehicle": 0.04,
                "pedestrian": 0.2, "motorcycle": 0.05, "bicycle": 0.07, "traffic_cone": 0.1, "barrier": 0.1}
DISTRACTORS = ("static_object.bicycle_rack", "human.pedestrian.wheelchair", "movable_object.pushable_pullable")
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
ANCHOR_AHEAD = (-8.0, 20.0)     # where the first instance of each class goes, relative to the ego start (m)
ANCHOR_ORDER = ("traffic_cone", "barrier", "bicycle", "pedestrian", "motorcycle", "construction_vehicle",
                "trailer", "bus", "truck", "car")   # small things first: big ones must then fit around them
SIGHT_HEIGHT = 2.5              # things reaching below this height block an anchor's line of sight (m)


@dataclass
class Layout:
    roads: list[Path]
    crossings: list[float]
    ego_path: Path
    ego_start: float
    things: list[Thing]
    classes: np.ndarray


def _rect(xy: np.ndarray, yaw: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Footprints ``[T, 4, 2]`` of the local rectangle [lo, hi] (x, y) at poses xy ``[T, 2]``, yaw ``[T]``."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = np.array([lo[0], hi[0], hi[0], lo[0]])
    ly = np.array([lo[1], lo[1], hi[1], hi[1]])
    x = xy[:, 0:1] + c * lx - s * ly
    y = xy[:, 1:2] + s * lx + c * ly
    return np.stack([x, y], -1)


def rects_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quads ``a``, ``b`` ``[..., 4, 2]`` (broadcast) -> ``[...]`` bool."""
    a, b = np.broadcast_arrays(a, b)
    edges = np.concatenate([np.roll(a, -1, -2)[..., :2, :] - a[..., :2, :],
                            np.roll(b, -1, -2)[..., :2, :] - b[..., :2, :]], -2)     # ... x 4 x 2
    axes = np.stack([-edges[..., 1], edges[..., 0]], -1)
    pa = np.einsum("...kd,...jd->...kj", axes, a)
    pb = np.einsum("...kd,...jd->...kj", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


class Placer:
    """Keeps the footprints of everything placed so far and tests candidates against them."""

    def __init__(self, main: Path, section: CrossSection, classes: np.ndarray, times: np.ndarray):
        self.main, self.section, self.classes, self.times = main, section, classes, times
        self.things: list[Thing] = []
        self._fp: list[np.ndarray] = []    # each T x 4 x 2 (static ones repeated)
        self._z: list[tuple[float, float]] = []
        self._stack: tuple | None = None

    def road_point(self, s: float, d: float) -> tuple[np.ndarray, float]:
        """Global xy and road heading at centreline distance ``s``, lateral offset ``d``."""
        xy, h = self.main.at(np.array([s]))
        h = float(h[0])
        return xy[0] + d * np.array([-np.sin(h), np.cos(h)]), h

    def lane_path(self, d: float, forward: bool) -> tuple[Path, callable]:
        """The extended parallel path at ``d`` in the driving direction, and centreline s -> distance on it."""
        off = self.main.offset(d)
        ext = off.extended(EXTEND)
        if forward:
            return ext, lambda s: float(np.interp(s, self.main.length, off.length)) + EXTEND
        rev = ext.reversed()
        return rev, lambda s: rev.total - (float(np.interp(s, self.main.length, off.length)) + EXTEND)

    def footprints(self, thing: Thing) -> list[tuple[np.ndarray, float, float]]:
        """Placement records of ``thing``: footprints ``[T, 4, 2]`` with their height band."""
        xy, yaw = thing.pose(self.times)
        return [(_rect(xy, yaw, lo, hi), z0, z1) for z0, z1, lo, hi in thing.records]

    def free(self, thing: Thing, margin: float = 0.0) -> bool:
        """True if ``thing`` never overlaps anything placed (in plan view, within a shared height band)."""
        return self.free_records(self.footprints(_grown(thing, margin)))

    def free_records(self, records: list[tuple[np.ndarray, float, float]]) -> bool:
        """True if no footprint ``[T, 4, 2]`` (with its height band) overlaps a placed one at the same time."""
        if not self._fp:
            return True
        if self._stack is None:
            fp = np.stack(self._fp)                                   # P x T x 4 x 2
            centre = fp.mean(-2)
            self._stack = (fp, centre, np.linalg.norm(fp - centre[..., None, :], axis=-1).max(-1), np.array(self._z))
        fp_all, c_all, r_all, z_all = self._stack
        for fp, z0, z1 in records:
            c = fp.mean(-2)
            r = np.linalg.norm(fp - c[..., None, :], axis=-1).max(-1)
            near = np.linalg.norm(c_all - c, axis=-1) < r_all + r    # P x T bounding circles meet
            near &= ((z_all[:, 0] < z1) & (z0 < z_all[:, 1]))[:, None]
            if near.any():
                p, t = np.nonzero(near)
                if rects_overlap(fp[t], fp_all[p, t]).any():
                    return False
        return True

    def sightline(self, eye: np.ndarray, target: np.ndarray, start: float = 3.0, width: float = 0.4) -> np.ndarray:
        """A corridor ``[T, 4, 2]`` from ``start`` m past ``eye`` to ``target``, present only at t = 0."""
        delta = target - eye
        dist = float(np.linalg.norm(delta))
        fp = np.full((len(self.times), 4, 2), -1e7)
        if dist > start + 0.5:
            yaw = float(np.arctan2(delta[1], delta[0]))
            lo, hi = np.array([start, -width / 2]), np.array([dist - 0.3, width / 2])
            fp[np.argmin(np.abs(self.times))] = _rect(eye[None], np.array([yaw]), lo, hi)[0]
        return fp

    def add(self, thing: Thing) -> None:
        for fp, z0, z1 in self.footprints(thing):
            self.block(fp, z0, z1)
        self.things.append(thing)

    def block(self, fp: np.ndarray, z0: float, z1: float) -> None:
        """Reserve footprints ``[T, 4, 2]`` in the height band [z0, z1] (e.g. for the ego)."""
        self._fp.append(fp)
        self._z.append((z0, z1))
        self._stack = None

    def surface(self, thing: Thing, allowed: tuple[int, ...], spacing: float = 1.0) -> bool:
        """True if the ground under the whole (static) footprint of ``thing`` is of an allowed class."""
        w, l = thing.size[0], thing.size[1]
        u = np.linspace(-0.5, 0.5, max(2, int(l / spacing) + 2)) * l
        v = np.linspace(-0.5, 0.5, max(2, int(w / spacing) + 2)) * w
        uu, vv = np.meshgrid(u, v)
        c, s = np.cos(thing.yaw), np.sin(thing.yaw)
        pts = thing.xy + np.stack([c * uu - s * vv, s * uu + c * vv], -1)
        return bool(np.isin(ground.lookup(self.classes, pts), allowed).all())

    def try_add(self, thing: Thing, margin: float = 0.25, allowed: tuple[int, ...] | None = None) -> bool:
        """Add ``thing`` if its ground is ``allowed`` and it stays ``margin`` clear of everything; True if added."""
        if allowed is not None and not self.surface(thing, allowed):
            return False
        if not self.free(thing, margin):
            return False
        self.add(thing)
        return True


def _grown(thing: Thing, margin: float) -> Thing:
    """A copy of ``thing`` whose placement records are ``margin`` larger on every side."""
    grown = [(z0, z1, lo - margin, hi + margin) for z0, z1, lo, hi in thing.records]
    return Thing(thing.template, thing.category, thing.size, thing.role, thing.xy, thing.yaw, thing.path,
                 thing.start, thing.speed, thing.rider, grown)


def _box_records(size: np.ndarray) -> list:
    w, l, h = size
    return [(0.0, float(h), np.array([-l / 2, -w / 2]), np.array([l / 2, w / 2]))]


def make_thing(template: str, category: str, size: np.ndarray, role: str, xy: np.ndarray, yaw: float,
               *, path: Path | None = None, start: float = 0.0, speed: float = 0.0, rider: bool = False) -> Thing:
    """A thing whose placement record is its whole box."""
    return Thing(template, category, np.asarray(size, dtype=np.float64), role, np.asarray(xy, dtype=np.float64),
                 float(yaw), path, start, speed, rider, _box_records(size))


def draw_size(rng: np.random.Generator, name: str) -> np.ndarray:
    """Per-instance (w, l, h): the class prior with each dimension within +-SIZE_VARIATION."""
    return np.array(SIZE_PRIOR[name]) * rng.uniform(1 - SIZE_VARIATION, 1 + SIZE_VARIATION, 3)


# ----------------------------------------------------------------------------- object roles
@dataclass
class Context:
    """What the role functions need: placer, random stream, timing and where the ego is."""

    placer: Placer
    rng: np.random.Generator
    ego_s: callable               # time -> centreline distance of the ego
    duration: float
    crossings: list[float]
    workzones: list[tuple[float, int]]
    lidar_xy: np.ndarray = None   # where the ego's LiDAR is at t = 0 (anchors must be in its view)
    grow: float = 0.0             # widening of the anchor window after failed attempts (m)


def _side(ctx: Context) -> int:
    return int(ctx.rng.choice([-1, 1]))


def _mover(ctx: Context, template: str, category: str, size: np.ndarray, *, d: float, forward: bool, speed: float,
           s_window: tuple[float, float], t_at: float, rider: bool = False) -> Thing:
    """A thing driving/walking along the parallel at ``d``, at centreline s in ``s_window`` at time ``t_at``."""
    path, dist = ctx.placer.lane_path(d, forward)
    s = ctx.rng.uniform(*s_window)
    xy, h = ctx.placer.road_point(s, d)
    return make_thing(template, category, size, "moving", xy, h, path=path, start=dist(s) - speed * t_at, speed=speed,
                      rider=rider)


def _static(ctx: Context, template: str, category: str, size: np.ndarray, *, role: str, s: float, d: float,
            yaw_offset: float, rider: bool = False) -> Thing:
    xy, h = ctx.placer.road_point(s, d)
    return make_thing(template, category, size, role, xy, h + yaw_offset, rider=rider)


def _windows(ctx: Context, anchor: bool) -> tuple[tuple[float, float], tuple[float, float], float]:
    """(static s window, mover s window, mover reference time)."""
    e0, e1 = ctx.ego_s(0.0), ctx.ego_s(ctx.duration)
    if anchor:
        w = (e0 + ANCHOR_AHEAD[0] - ctx.grow / 2, e0 + ANCHOR_AHEAD[1] + ctx.grow / 2)
        return w, w, 0.0
    tm = float(ctx.rng.uniform(0, ctx.duration))
    em = ctx.ego_s(tm)
    return (e0 - 40.0, e1 + 50.0), (em - 50.0, em + 50.0), tm


def vehicle(ctx: Context, cls: str, moving: bool, anchor: bool) -> tuple[Thing, tuple | str | None]:
    """A car, truck, bus, trailer or construction vehicle: driving in a lane, stopped in one, or parked."""
    rng, sec = ctx.rng, ctx.placer.section
    size = draw_size(rng, cls)
    category = {"car": "vehicle.car", "truck": "vehicle.truck", "trailer": "vehicle.trailer",
                "construction_vehicle": "vehicle.construction",
                "bus": "vehicle.bus.bendy" if size[1] > 12.3 else "vehicle.bus.rigid"}[cls]
    static_w, mover_w, tm = _windows(ctx, anchor)
    side = _side(ctx)
    if cls == "construction_vehicle" and ctx.workzones and not (anchor or moving):
        s0, side = ctx.workzones[int(rng.integers(len(ctx.workzones)))]
        static_w = (s0 - 12.0, s0 + 12.0)
    lane_d = sec.lane_centre(int(rng.integers(sec.lanes)), side) + rng.uniform(-0.2, 0.2)
    heading = 0.0 if side < 0 else np.pi          # traffic keeps right
    if moving:
        speed = rng.uniform(1.0, 4.0) if cls == "construction_vehicle" else rng.uniform(4.0, 13.0)
        return _mover(ctx, cls, category, size, d=lane_d, forward=side < 0, speed=speed, s_window=mover_w,
                      t_at=tm), None
    s = rng.uniform(*static_w)
    if rng.random() < 0.2 and cls != "trailer":
        return _static(ctx, cls, category, size, role="stopped", s=s, d=lane_d, yaw_offset=heading), (ground.ROAD,)
    d = side * (sec.half_road - 0.25 - size[0] / 2)
    return _static(ctx, cls, category, size, role="parked", s=s, d=d, yaw_offset=heading + rng.normal(0, 0.03)), "kerb"


def pedestrian(ctx: Context, moving: bool, anchor: bool, category: str = "") -> tuple[Thing, tuple | None]:
    """A pedestrian walking along a sidewalk or over a crossing, standing, or sitting at the back of it."""
    rng, sec = ctx.rng, ctx.placer.section
    size = draw_size(rng, "pedestrian")
    category = category or ("human.pedestrian.child" if size[2] < 1.6 else
                            str(rng.choice(["human.pedestrian.adult"] * 12 + ["human.pedestrian.construction_worker",
                                                                              "human.pedestrian.police_officer"])))
    static_w, mover_w, tm = _windows(ctx, anchor)
    side = _side(ctx)
    walk_d = side * (sec.half_road + rng.uniform(1.0, max(1.1, sec.sidewalk - 0.6)))
    if moving and ctx.crossings and rng.random() < 0.35 and not anchor:
        return _crossing_walker(ctx, size, category, tm), None
    if moving:
        speed = rng.uniform(0.8, 1.7)
        return _mover(ctx, "pedestrian_walking", category, size, d=walk_d, forward=bool(rng.random() < 0.5),
                      speed=speed,
                      s_window=mover_w, t_at=tm), None
    s = rng.uniform(*static_w)
    if rng.random() < 0.25:
        size = size * np.array([1.0, 1.35, 0.68])
        d = side * (sec.half_width - 0.3 - size[1] / 2)
        return _static(ctx, "pedestrian_sitting", category, size, role="sitting", s=s, d=d,
                       yaw_offset=-side * np.pi / 2), \
            (ground.SIDEWALK,)
    return _static(ctx, "pedestrian", category, size, role="standing", s=s, d=walk_d,
                   yaw_offset=rng.uniform(-np.pi, np.pi)), (ground.SIDEWALK,)


def _crossing_walker(ctx: Context, size: np.ndarray, category: str, tm: float) -> Thing:
    """A pedestrian crossing the main road on a zebra crossing (waits on the kerb before and after)."""
    rng, placer = ctx.rng, ctx.placer
    s = ctx.crossings[int(rng.integers(len(ctx.crossings)))] + rng.uniform(-1.2, 1.2)
    reach = placer.section.half_road + 1.0
    a, _ = placer.road_point(s, -reach)
    b, _ = placer.road_point(s, reach)
    ends = np.stack([a, b]) if rng.random() < 0.5 else np.stack([b, a])
    path = Path.from_points(ends)
    speed = rng.uniform(0.9, 1.5)
    start = rng.uniform(0, path.total) - speed * tm
    xy, h = path.at(np.array([start]))
    return make_thing("pedestrian_walking", category, size, "moving", xy[0], float(h[0]), path=path, start=start,
                      speed=speed)


def cycle(ctx: Context, cls: str, moving: bool, anchor: bool) -> tuple[Thing, tuple | None]:
    """A bicycle or motorcycle: ridden along the kerb side of the outer lane, or parked (no rider)."""
    rng, sec = ctx.rng, ctx.placer.section
    size = draw_size(rng, cls)
    category = "vehicle.bicycle" if cls == "bicycle" else "vehicle.motorcycle"
    static_w, mover_w, tm = _windows(ctx, anchor)
    side = _side(ctx)
    if moving:
        size = size * np.array([1.0, 1.0, 1.3])
        d = side * (sec.carriageway - 0.4 - size[0] / 2)
        speed = rng.uniform(2.5, 6.5) if cls == "bicycle" else rng.uniform(5.0, 12.0)
        return _mover(ctx, cls, category, size, d=d, forward=side < 0, speed=speed, s_window=mover_w, t_at=tm,
                      rider=True), None
    s = rng.uniform(*static_w)
    if cls == "motorcycle" and rng.random() < 0.5:
        d = side * (sec.carriageway + sec.parking / 2)
        return _static(ctx, cls, category, size, role="parked", s=s, d=d, yaw_offset=rng.normal(0, 0.2)), (ground.ROAD,)
    d = side * (sec.half_road + 0.35 + size[1] / 2)
    return _static(ctx, cls, category, size, role="parked", s=s, d=d,
                   yaw_offset=np.pi / 2 + rng.normal(0, 0.15)), (ground.SIDEWALK,)


def roadwork(ctx: Context, cls: str, anchor: bool) -> tuple[Thing, tuple | None]:
    """A traffic cone or barrier: in a work zone along the kerb or a lane line, or along the kerb anywhere."""
    rng, sec = ctx.rng, ctx.placer.section
    size = draw_size(rng, cls)
    static_w, _, _ = _windows(ctx, anchor)
    side = _side(ctx)
    if ctx.workzones and (anchor or rng.random() < 0.7):
        s0, side = ctx.workzones[0] if anchor else ctx.workzones[int(rng.integers(len(ctx.workzones)))]
        if not anchor:
            static_w = (s0 - 15.0, s0 + 15.0)
    s = rng.uniform(*static_w)
    if cls == "traffic_cone":
        d = side * (sec.carriageway + rng.uniform(0.2, sec.parking - 0.25)) if rng.random() < 0.7 else \
            side * sec.lane_width * int(rng.integers(1, sec.lanes + 1)) + rng.normal(0, 0.1)
        return _static(ctx, cls, "movable_object.trafficcone", size, role="static", s=s, d=d,
                       yaw_offset=rng.uniform(-np.pi, np.pi)), \
            (ground.ROAD,)
    d = side * (sec.carriageway + rng.uniform(0.35, max(0.4, sec.parking - 0.35)))
    return _static(ctx, cls, "movable_object.barrier", size, role="static", s=s, d=d,
                   yaw_offset=np.pi / 2 + rng.normal(0, 0.05)), \
        (ground.ROAD,)


def propose(ctx: Context, cls: str, moving: bool, anchor: bool) -> tuple[Thing, tuple | str | None]:
    """A candidate of detection class ``cls`` and the ground it needs (classes, "kerb", or None)."""
    if cls in VEHICLES:
        return vehicle(ctx, cls, moving and cls != "trailer", anchor)
    if cls == "pedestrian":
        return pedestrian(ctx, moving, anchor)
    if cls in ("bicycle", "motorcycle"):
        return cycle(ctx, cls, moving, anchor)
    return roadwork(ctx, cls, anchor)


def _place(ctx: Context, proposal: tuple[Thing, tuple | str | None], anchor: bool = False) -> bool:
    """Add a proposed thing if its ground fits and it collides with nothing; an anchor also needs a clear
    line of sight from the ego's LiDAR at t = 0, which stays reserved afterwards."""
    thing, need = proposal
    placer = ctx.placer
    if need == "kerb":
        if not placer.surface(thing, (ground.ROAD,)):
            return False
        side = np.sign(np.dot(thing.xy - placer.main.at(np.array([_nearest_s(placer, thing.xy)]))[0][0],
                              _left(thing.yaw)))
        probe = thing.xy + side * _left(thing.yaw) * (thing.size[0] / 2 + 0.5)
        if ground.lookup(placer.classes, probe[None])[0] not in (ground.KERB, ground.SIDEWALK):
            return False
        need = None
    if need is not None and not placer.surface(thing, need):
        return False
    if not placer.free(thing, margin=0.3 if thing.category.startswith("vehicle") else 0.15):
        return False
    sight = [(placer.sightline(ctx.lidar_xy, thing.pose(np.zeros(1))[0][0]), 0.0, SIGHT_HEIGHT)] if anchor else []
    if sight and not placer.free_records(sight):
        return False
    placer.add(thing)
    for fp, z0, z1 in sight:
        placer.block(fp, z0, z1)
    return True


def _left(yaw: float) -> np.ndarray:
    return np.array([-np.sin(yaw), np.cos(yaw)])


def _nearest_s(placer: Placer, xy: np.ndarray) -> float:
    i = int(np.argmin(np.sum((placer.main.xy - xy) ** 2, axis=1)))
    return float(placer.main.length[i])


def object_classes(cfg: SynthConfig, rng: np.random.Generator) -> list[str]:
    """Classes of the ``cfg.objects`` annotated objects: one of each first, the rest by frequency."""
    extra = max(0, cfg.objects - len(DETECTION_CLASSES))
    weights = np.array([CLASS_WEIGHT[c] for c in DETECTION_CLASSES])
    draws = rng.choice(len(DETECTION_CLASSES), size=extra, p=weights / weights.sum())
    return list(DETECTION_CLASSES[:cfg.objects]) + [DETECTION_CLASSES[i] for i in draws]


def place_objects(ctx: Context, cfg: SynthConfig, classes: list[str], anchor: bool) -> None:
    """Place objects of ``classes``; anchors go near the ego's start, in its LiDAR's view at t = 0 (the window
    widens while they fail, for each class no further than its evaluation range allows)."""
    for cls in classes:
        moving = bool(ctx.rng.random() < cfg.moving_fraction)
        rate = (CLASS_RANGE[cls] - 20.0) / 30.0        # vehicles may go further out than cones
        for attempt in range(60):
            ctx.grow = rate * attempt
            if _place(ctx, propose(ctx, cls, moving and not (anchor and attempt >= 10), anchor), anchor):
                break
    ctx.grow = 0.0


def place_distractors(ctx: Context, cfg: SynthConfig) -> None:
    """Non-detection annotations: a bicycle rack full of bicycles first (in the LiDAR's view at t = 0 if at all
    possible, so the devkit's bike-rack filter has work to do), then wheelchairs and pushables."""
    for i in range(cfg.distractors):
        category = DISTRACTORS[0] if i == 0 else DISTRACTORS[1 + (i - 1) % 2]
        for attempt in range(80):
            ctx.grow = 0.5 * min(attempt, 40)
            if category == DISTRACTORS[0] and bicycle_rack(ctx, anchor=attempt < 60):
                break
            if category != DISTRACTORS[0] and _place(ctx, sidewalk_item(ctx, category)):
                break
    ctx.grow = 0.0


def bicycle_rack(ctx: Context, anchor: bool) -> bool:
    """A rack along the kerb or the back of the sidewalk with bicycles parked across it (their centres inside
    the rack's box); an anchored rack also needs a clear line of sight from the ego's LiDAR at t = 0."""
    rng, placer, sec = ctx.rng, ctx.placer, ctx.placer.section
    static_w, _, _ = _windows(ctx, True)
    side = _side(ctx)
    size = np.array([1.9, rng.uniform(3.5, 7.0), 1.15])
    s = rng.uniform(*static_w)
    d = sec.half_road + 0.3 + size[0] / 2 if rng.random() < 0.5 else sec.half_width - 0.2 - size[0] / 2
    rack = _static(ctx, "bicycle_rack", "static_object.bicycle_rack", size, role="static", s=s, d=side * d,
                   yaw_offset=0.0)
    sight = placer.sightline(ctx.lidar_xy, rack.xy) if anchor else np.full((len(placer.times), 4, 2), -1e7)
    if not placer.surface(rack, (ground.SIDEWALK, ground.KERB)) or not placer.free(rack, 0.2) \
            or not placer.free_records([(sight, 0.0, SIGHT_HEIGHT)]):
        return False
    slots = np.arange(-size[1] / 2 + 0.45, size[1] / 2 - 0.4, 0.75)
    keep = slots[rng.random(len(slots)) < 0.7] if len(slots) > 1 else slots
    c, s_ = np.cos(rack.yaw), np.sin(rack.yaw)
    for x in keep if len(keep) else slots[:1]:
        bike = make_thing("bicycle", "vehicle.bicycle", draw_size(rng, "bicycle") * np.array([1, 1, 0.95]), "parked",
                          rack.xy + x * np.array([c, s_]), rack.yaw + np.pi / 2 + rng.normal(0, 0.05))
        placer.add(bike)
    placer.add(rack)
    placer.block(sight, 0.0, SIGHT_HEIGHT)
    return True


def sidewalk_item(ctx: Context, category: str) -> tuple[Thing, tuple]:
    """A wheelchair user (moving or not) or a pushable/pullable object on the sidewalk."""
    rng, sec = ctx.rng, ctx.placer.section
    name = "wheelchair" if category == "human.pedestrian.wheelchair" else "pushable_pullable"
    size = draw_size(rng, name)
    static_w, mover_w, tm = _windows(ctx, False)
    side = _side(ctx)
    d = side * (sec.half_road + rng.uniform(1.0, max(1.1, sec.sidewalk - 0.7)))
    if name == "wheelchair" and rng.random() < 0.5:
        return _mover(ctx, name, category, size, d=d, forward=bool(rng.random() < 0.5), speed=rng.uniform(0.5, 1.2),
                      s_window=mover_w, t_at=tm), None
    return _static(ctx, name, category, size, role="standing" if name == "wheelchair" else "static",
                   s=rng.uniform(*static_w), d=d, yaw_offset=rng.uniform(-np.pi, np.pi)), (ground.SIDEWALK,)


# ----------------------------------------------------------------------------- structures
def place_structures(ctx: Context, cfg: SynthConfig) -> None:
    """Buildings (front row along the sidewalks, taller ones further back), lamp posts, trees and walls."""
    n = cfg.structures
    n_build = int(round(0.5 * n))
    n_back = n_build // 3
    n_poles = int(round(0.2 * n))
    n_trees = int(round(0.15 * n))
    n_walls = max(0, n - n_build - n_poles - n_trees)
    e0, e1 = ctx.ego_s(0.0), ctx.ego_s(ctx.duration)
    for side in (-1, 1):
        count = (n_build - n_back) // 2 + (1 if side < 0 and (n_build - n_back) % 2 else 0)
        _building_row(ctx, side, count, e0 - 50.0)
    for _ in range(n_back):
        _retry(ctx, lambda: _building(ctx, _side(ctx), ctx.rng.uniform(e0 - 50, e1 + 90), True))
    for _ in range(n_poles):
        _retry(ctx, lambda: _lamp_post(ctx, _side(ctx), ctx.rng.uniform(e0 - 30, e1 + 60)))
    for _ in range(n_trees):
        _retry(ctx, lambda: _tree(ctx, _side(ctx), ctx.rng.uniform(e0 - 30, e1 + 60)))
    for _ in range(n_walls):
        _retry(ctx, lambda: _wall(ctx, _side(ctx), ctx.rng.uniform(e0 - 40, e1 + 70)))


def _retry(ctx: Context, make: callable, tries: int = 25) -> None:
    for _ in range(tries):
        if ctx.placer.try_add(*make()):
            return


def _building_row(ctx: Context, side: int, count: int, s: float) -> None:
    """``count`` buildings side by side along one side of the road, starting at centreline distance ``s``."""
    placed, tries = 0, 0
    s += ctx.rng.uniform(0, 8)
    while placed < count and tries < 4 * count + 10:
        thing, margin, allowed = _building(ctx, side, s, False)
        tries += 1
        if ctx.placer.try_add(thing, margin, allowed):
            placed += 1
            s += thing.size[1] + ctx.rng.uniform(0.5, 6.0)
        else:
            s += ctx.rng.uniform(4.0, 10.0)


def _building(ctx: Context, side: int, s: float, back: bool) -> tuple[Thing, float, tuple]:
    rng, sec = ctx.rng, ctx.placer.section
    width = rng.uniform(8.0, 24.0)
    depth = rng.uniform(8.0, 20.0)
    floors = int(rng.integers(4, 14) if back else rng.integers(2, 9))
    height = floors * rng.uniform(3.0, 3.6) + rng.uniform(0.3, 1.5)
    setback = rng.uniform(18.0, 40.0) if back else rng.uniform(0.3, 4.0)
    d = side * (sec.half_width + setback + depth / 2)
    template = "building_tiered" if rng.random() < 0.25 else "building"
    xy, h = ctx.placer.road_point(s + width / 2, d)
    return make_thing(template, "", np.array([depth, width, height]), "structure", xy, h), 0.0, (ground.VERGE,)


def _lamp_post(ctx: Context, side: int, s: float) -> tuple[Thing, float, tuple]:
    """A street lamp at the kerb; its arm (the box's length) reaches over the road."""
    rng, sec = ctx.rng, ctx.placer.section
    arm, height = rng.uniform(1.6, 2.6), rng.uniform(6.5, 9.0)
    post = 0.08 * arm
    pole_xy, h = ctx.placer.road_point(s, side * (sec.half_road + 0.45))
    yaw = h - side * np.pi / 2                   # local +x points at the road
    xy = pole_xy + (arm / 2 - post / 2) * np.array([np.cos(yaw), np.sin(yaw)])
    thing = make_thing("lamp_post", "", np.array([0.25, arm, height]), "structure", xy, yaw)
    thing.records = [(0.0, height, np.array([-arm / 2, -0.2]), np.array([-arm / 2 + post, 0.2])),
                     (height * 0.9, height, np.array([-arm / 2, -0.2]), np.array([arm / 2, 0.2]))]
    return thing, 0.1, (ground.SIDEWALK, ground.KERB, ground.ROAD)


def _tree(ctx: Context, side: int, s: float) -> tuple[Thing, float, tuple]:
    rng, sec = ctx.rng, ctx.placer.section
    crown, height = rng.uniform(2.2, 3.6), rng.uniform(6.5, 9.5)
    xy, h = ctx.placer.road_point(s, side * (sec.half_width - min(crown / 2, sec.sidewalk - 0.5)))
    thing = make_thing("tree", "", np.array([crown, crown, height]), "structure", xy, rng.uniform(-np.pi, np.pi))
    trunk = 0.06 * crown
    thing.records = [(0.0, 0.4 * height, np.array([-trunk, -trunk]), np.array([trunk, trunk])),
                     (0.35 * height, height, np.array([-crown / 2, -crown / 2]), np.array([crown / 2, crown / 2]))]
    return thing, 0.1, (ground.SIDEWALK, ground.KERB, ground.VERGE, ground.ROAD)


def _wall(ctx: Context, side: int, s: float) -> tuple[Thing, float, tuple]:
    rng, sec = ctx.rng, ctx.placer.section
    size = np.array([rng.uniform(0.25, 0.45), rng.uniform(5.0, 16.0), rng.uniform(0.8, 2.6)])
    xy, h = ctx.placer.road_point(s, side * (sec.half_width + 0.2 + size[0] / 2))
    return make_thing("wall", "", size, "structure", xy, h), 0.05, (ground.VERGE,)


# ----------------------------------------------------------------------------- the scene
def _streets(main: Path, section: CrossSection, turn: Turn | None, e0: float, e1: float,
             rng: np.random.Generator) -> tuple[list[Path], list[float]]:
    """Cross streets (at the turn, or one crossing the straight road) and zebra crossings on the main road."""
    roads, crossings = [], []
    if turn is not None:
        end = turn.start + abs(turn.angle) * turn.radius
        (pa,), (ha,) = main.at(np.array([turn.start]))
        (pb,), (hb,) = main.at(np.array([end]))
        a_dir, b_dir = np.array([np.cos(ha), np.sin(ha)]), np.array([np.cos(hb), np.sin(hb)])
        roads.append(Path.from_points(pa + np.linspace(0, 80, 41)[:, None] * a_dir))
        roads.append(Path.from_points(pb - np.linspace(0, 80, 41)[::-1, None] * b_dir))
        crossings += [turn.start - section.half_width - 2.5, end + section.half_width + 2.5]
    elif rng.random() < 0.7:
        s = float(rng.uniform(e0 + 28.0, max(e0 + 30.0, e1 + 40.0)))
        (p,), (h,) = main.at(np.array([s]))
        n = np.array([-np.sin(h), np.cos(h)])
        roads.append(Path.from_points(p + np.linspace(-80, 80, 81)[:, None] * n))
        crossings += [s - section.half_width - 2.5, s + section.half_width + 2.5]
    if rng.random() < 0.5:
        crossings.append(float(rng.uniform(e0 + 8.0, e1 + 30.0)))
    return roads, crossings


def _shift(paths: list[Path], main: Path, e0: float, e1: float) -> tuple[list[Path], tuple[int, int]]:
    """Translate all paths so the raster window around the visited road starts at (0, 0)."""
    keep = (main.length >= e0 - 60.0) & (main.length <= e1 + 100.0)
    pts = np.concatenate([main.xy[keep]] + [p.xy for p in paths])
    lo = pts.min(0) - MARGIN
    hi = pts.max(0) + MARGIN
    shape = (int(np.ceil((hi[1] - lo[1]) / ground.RES)), int(np.ceil((hi[0] - lo[0]) / ground.RES)))
    return [Path.from_points(p.xy - lo) for p in [main] + paths], shape


def _ground(cfg: SynthConfig, scene: int, route: Route) -> tuple[list[Path], list[float], np.ndarray]:
    """Streets (main road first) moved into the raster window, zebra crossings and the surface classes."""
    rng = scene_rng(cfg, scene, "layout")
    e0, e1 = LEAD_IN, LEAD_IN + route.travelled
    streets, crossings = _streets(route.main, route.section, route.turn, e0, e1, rng)
    if np.isfinite(route.plan.stop_time):       # the ego stops in front of a crossing
        crossings.append(LEAD_IN + float(route.profile.distance(np.array(route.plan.stop_time)))
                         + rng.uniform(6.0, 9.0))
    roads, shape = _shift(streets, route.main, e0, e1)
    return roads, crossings, ground.class_raster(shape, roads, route.section)


def _context(cfg: SynthConfig, scene: int, route: Route, roads: list[Path], classes: np.ndarray,
             crossings: list[float]) -> tuple[Context, Path]:
    """The placement context (the ego's swept footprint already reserved) and the ego lane."""
    main = roads[0]
    ego_path = main.offset(route.ego_offset)
    duration = (cfg.keyframes - 1) * KEYFRAME_DT
    placer = Placer(main, route.section, classes, np.arange(-0.3, duration + 0.35, CHECK_DT))
    def ego_dist(t):
        return LEAD_IN + route.profile.distance(np.asarray(t, dtype=np.float64))

    ego_lo, ego_hi = np.array([EGO_BOX[0], -EGO_BOX[2]]), np.array([EGO_BOX[1], EGO_BOX[2]])
    placer.block(_rect(*ego_path.at(ego_dist(placer.times)), ego_lo, ego_hi), 0.0, EGO_BOX[3])
    def ego_s(t):
        return float(np.interp(ego_dist(np.array(t)), ego_path.length, main.length))

    rng = scene_rng(cfg, scene, "objects")
    workzones = [(ego_s(0.0) + float(rng.uniform(2.0, 18.0)), int(rng.choice([-1, 1])))]
    if rng.random() < 0.5:
        workzones.append((float(rng.uniform(ego_s(0.0) + 20, ego_s(duration) + 40)), int(rng.choice([-1, 1]))))
    (xy0,), (yaw0,) = ego_path.at(ego_dist(np.zeros(1)))
    lidar_xy = xy0 + LIDAR_X * np.array([np.cos(yaw0), np.sin(yaw0)])
    return Context(placer, rng, ego_s, duration, crossings, workzones, lidar_xy), ego_path


def lay_out(cfg: SynthConfig, scene: int, route: Route) -> Layout:
    """Streets, ground classes and every placed thing of one scene: anchors (one object of each class in view
    of the ego's start), distractors, the other objects, then the static structures around them."""
    roads, crossings, classes = _ground(cfg, scene, route)
    ctx, ego_path = _context(cfg, scene, route, roads, classes, crossings)
    order = object_classes(cfg, ctx.rng)
    n_anchor = min(len(order), len(DETECTION_CLASSES))
    place_objects(ctx, cfg, sorted(order[:n_anchor], key=ANCHOR_ORDER.index), anchor=True)
    place_distractors(ctx, cfg)
    place_objects(ctx, cfg, order[n_anchor:], anchor=False)
    place_structures(ctx, cfg)
    return Layout(roads, crossings, ego_path, LEAD_IN, ctx.placer.things, classes)
