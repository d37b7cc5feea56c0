"""One synthetic scene: road, ego motion, placed objects and structures, sun, sensor rig and timing.

:func:`build_world` is a pure function of ``(cfg, scene_index)`` (every random draw comes from
``numpy.random.default_rng([cfg.seed, scene_index, purpose])``), so any frame can be re-rendered exactly.
Time ``t`` is in seconds since the scene's first LIDAR_TOP keyframe; keyframe ``k`` is at ``t = k / 2``.
Frames: global (x, y metres, z up, ground z = 0); an object's own frame has x along its heading (length),
y to its left (width), z up, origin at the centre of its box.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import cv2
import numpy as np

from pipelines.core.config import SynthConfig
from pipelines.core.geometry import make_transform, rot_z
from pipelines.core.vocabulary import CAMERAS, CATEGORY_TO_DETECTION
from pipelines.synth import ground, layout, shapes
from pipelines.synth.layout import Thing
from pipelines.synth.road import KEYFRAME_DT, CrossSection, Path, Plan, SpeedProfile, plan_route, scene_rng

TIME_BASE_US = 1533081600000000   # 2018-08-01 00:00 UTC; scene s starts an hour after scene s - 1
TIME_LEAD = 1.0                    # s between a scene's base timestamp and its first keyframe


def timestamp_us(scene: int, t: float) -> int:
    """Integer-microsecond timestamp of scene time ``t`` (s)."""
    return TIME_BASE_US + scene * 3_600_000_000 + int(round((t + TIME_LEAD) * 1e6))


def scene_time(scene: int, timestamp: int) -> float:
    """Scene time (s) of a timestamp; sensors are simulated at exactly their recorded timestamps."""
    return (timestamp - TIME_BASE_US - scene * 3_600_000_000) / 1e6 - TIME_LEAD


def sensor_timestamps(scene: int, frame: int, time_offset: float, sweeps: int) -> list[int]:
    """Timestamps of a sensor at keyframe ``frame`` (first) and its ``sweeps`` sweeps before the next one."""
    t0 = frame * KEYFRAME_DT + time_offset
    return [timestamp_us(scene, t0 + j * KEYFRAME_DT / (sweeps + 1)) for j in range(sweeps + 1)]


# ----------------------------------------------------------------------------- things
@dataclass(frozen=True)
class Scenery:
    """All parts of all things as flat arrays (what the renderer needs)."""

    size: np.ndarray          # N x 3 (w, l, h)
    annotated: np.ndarray     # N bool
    first_part: np.ndarray    # N, parts of thing i are first_part[i] : first_part[i] + n_parts[i]
    n_parts: np.ndarray       # N
    lo: np.ndarray            # M x 3 part box min in its thing's frame (m)
    hi: np.ndarray            # M x 3 part box max
    colour: np.ndarray        # M x 3 albedo
    kind: np.ndarray          # M surface kind (shapes.PLAIN ...)
    scale: np.ndarray         # M texture feature size (m)
    amp: np.ndarray           # M texture contrast
    reflect: np.ndarray       # M LiDAR reflectivity
    seed: np.ndarray          # M texture offsets (m)
    planes: np.ndarray        # M x 2 x 4 chamfer half-spaces in its thing's frame (shapes.chamfer_planes)

    @functools.cached_property
    def planes32(self) -> np.ndarray:
        return self.planes.astype(np.float32)

    @functools.cached_property
    def chamfered(self) -> np.ndarray:
        """M bool: the part is cut by a chamfer plane."""
        return self.planes[..., :3].any((1, 2))

    @functools.cached_property
    def lo32(self) -> np.ndarray:
        return self.lo.astype(np.float32)

    @functools.cached_property
    def hi32(self) -> np.ndarray:
        return self.hi.astype(np.float32)


def _thing_parts(thing: Thing, world: int) -> tuple[shapes.Parts, np.ndarray]:
    """A thing's parts in its own frame (m) and their chamfer half-spaces ``[K, 2, 4]``."""
    unit = (shapes.rider_parts if thing.rider else shapes.template_parts)(thing.template, world)
    w, l, h = thing.size
    scale = np.array([l, w, h])
    shift = np.array([0.0, 0.0, h / 2])
    parts = dataclasses.replace(unit, lo=unit.lo * scale - shift, hi=unit.hi * scale - shift)
    return parts, shapes.chamfer_planes(parts.lo, parts.hi, parts.chamfers)


def build_scenery(things: list[Thing], rng: np.random.Generator, world: int = shapes.WORLD_VERSION) -> Scenery:
    """Flatten things into part arrays, drawing each instance's materials (``world``: the shapes' version)."""
    cols = {k: [] for k in ("lo", "hi", "planes", "colour", "kind", "scale", "amp", "reflect", "seed")}
    n_parts = []
    for thing in things:
        parts, planes = _thing_parts(thing, world)
        mats = shapes.materials(rng, _detection_class(thing))
        n_parts.append(len(parts.slots))
        cols["lo"].append(parts.lo)
        cols["hi"].append(parts.hi)
        cols["planes"].append(planes)
        for slot, drawn in zip(parts.slots, parts.drawn):
            m = mats[slot]
            cols["colour"].append(m.colour)
            cols["kind"].append(m.kind)
            cols["scale"].append(m.scale)
            cols["amp"].append(m.amp)
            cols["reflect"].append(m.reflect)
            cols["seed"].append(rng.uniform(0, 1000, 2) if drawn else np.zeros(2))
    n = np.array(n_parts, dtype=np.int64)
    return Scenery(
        size=np.array([t.size for t in things], dtype=np.float64).reshape(-1, 3),
        annotated=np.array([t.category != "" for t in things], dtype=bool),
        first_part=np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64), n_parts=n,
        lo=np.concatenate(cols["lo"]), hi=np.concatenate(cols["hi"]), planes=np.concatenate(cols["planes"]),
        colour=np.array(cols["colour"], dtype=np.float32), kind=np.array(cols["kind"], dtype=np.int64),
        scale=np.array(cols["scale"], dtype=np.float32), amp=np.array(cols["amp"], dtype=np.float32),
        reflect=np.array(cols["reflect"], dtype=np.float32), seed=np.array(cols["seed"], dtype=np.float32))


def _detection_class(thing: Thing) -> str:
    return CATEGORY_TO_DETECTION.get(thing.category, "")


# ----------------------------------------------------------------------------- the world
@dataclass
class World:
    """A scene: everything needed to render any sensor at any time."""

    cfg: SynthConfig
    index: int
    section: CrossSection
    roads: list[Path]             # main road first, then cross streets
    crossings: list[float]        # centreline distances of zebra crossings on the main road
    ego_path: Path                # the ego lane
    ego_start: float              # distance along ego_path at t = 0
    profile: SpeedProfile
    plan: Plan
    things: list[Thing]
    scenery: Scenery
    classes: np.ndarray           # ground surface classes (ground.RES texels)
    sun: np.ndarray               # unit vector towards the sun (global)
    sun_strength: float
    ambient: float
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    exposure: np.ndarray          # per-camera gain (6)
    description: str
    _colour: list | None = None

    @property
    def sun32(self) -> np.ndarray:
        return self.sun.astype(np.float32)

    @property
    def duration(self) -> float:
        return (self.cfg.keyframes - 1) * KEYFRAME_DT

    def ego_pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Times ``[T]`` -> ego origin xy ``[T, 2]`` and yaw ``[T]`` (ego frame origin on the ground)."""
        return self.ego_path.at(self.ego_start + self.profile.distance(np.atleast_1d(t)))

    def ego2global(self, t: float) -> np.ndarray:
        """Ego -> global ``[4, 4]`` at time ``t``."""
        xy, yaw = self.ego_pose(np.array([t]))
        return make_transform(np.array([xy[0, 0], xy[0, 1], 0.0]), rot_z(yaw[0]))

    def poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Box centres ``[N, 3]`` and headings ``[N]`` of all things at time ``t``."""
        xy = np.empty((len(self.things), 2))
        yaw = np.empty(len(self.things))
        for i, thing in enumerate(self.things):
            p, h = thing.pose(np.array([t]))
            xy[i], yaw[i] = p[0], h[0]
        return np.concatenate([xy, self.scenery.size[:, 2:3] / 2], axis=1), yaw

    def ground_colour(self) -> list[np.ndarray]:
        """The painted ground pyramid (built on first use)."""
        if self._colour is None:
            sun_z = max(self.sun[2], 0.0)
            factor = self.ambient / (self.ambient + self.sun_strength * sun_z)
            self._colour = ground.paint(self.classes, self.roads, self.section, self.crossings,
                                        _static_shadows(self), factor, scene_rng(self.cfg, self.index, "ground"))
        return self._colour


_UNIT_CORNERS = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T   # 8 x 3


def _static_shadows(world: World) -> list[np.ndarray]:
    """Ground polygons (global xy) shadowed by the parts of things that never move."""
    sun = world.sun
    drift = -sun[:2] / max(sun[2], 0.15)
    polys = []
    centres, yaws = world.poses(0.0)
    sc = world.scenery
    for i, thing in enumerate(world.things):
        if thing.path is not None and thing.speed > 0:
            continue
        sl = slice(sc.first_part[i], sc.first_part[i] + sc.n_parts[i])
        lo, hi = sc.lo[sl], sc.hi[sl]
        local = lo[:, None] + _UNIT_CORNERS[None] * (hi - lo)[:, None]                          # K x 8 x 3
        world_pts = np.einsum("ij,kpj->kpi", rot_z(yaws[i]), local) + centres[i]
        flat = world_pts[..., :2] + world_pts[..., 2:3] * drift
        for pts in flat:
            polys.append(cv2.convexHull(pts.astype(np.float32))[:, 0].astype(np.float64))
    return polys


# ----------------------------------------------------------------------------- building
def build_world(cfg: SynthConfig, scene: int) -> World:
    """Generate scene ``scene`` of the dataset described by ``cfg`` (deterministic)."""
    return _build_world_cached(cfg, scene)


@functools.lru_cache(maxsize=2)
def _build_world_cached(cfg: SynthConfig, scene: int) -> World:
    route = plan_route(cfg, scene)
    lay = layout.lay_out(cfg, scene, route)
    sun_rng = scene_rng(cfg, scene, "sun")
    az, el = sun_rng.uniform(-np.pi, np.pi), np.deg2rad(sun_rng.uniform(22, 60))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    scenery = build_scenery(lay.things, scene_rng(cfg, scene, "materials"), cfg.world)
    desc = _describe(route.section, route.plan, (cfg.keyframes - 1) * KEYFRAME_DT)
    return World(cfg=cfg, index=scene, section=route.section, roads=lay.roads, crossings=lay.crossings,
                 ego_path=lay.ego_path, ego_start=lay.ego_start, profile=route.profile, plan=route.plan,
                 things=lay.things, scenery=scenery, classes=lay.classes, sun=sun,
                 sun_strength=float(sun_rng.uniform(0.55, 0.8)),
                 ambient=float(sun_rng.uniform(0.32, 0.45)),
                 sky_zenith=np.array([0.3, 0.5, 0.85]) * sun_rng.uniform(0.85, 1.1),
                 sky_horizon=np.array([0.75, 0.8, 0.86]) * sun_rng.uniform(0.9, 1.05),
                 exposure=sun_rng.uniform(0.93, 1.07, len(CAMERAS)), description=desc)


def _describe(section: CrossSection, plan: Plan, duration: float) -> str:
    parts = [f"synthetic street, {section.lanes} lane(s) each way, ego at {plan.cruise:.1f} m/s"]
    if plan.turn_angle and plan.turn_time <= duration:
        parts.append(f"turns {'left' if plan.turn_angle > 0 else 'right'} {np.degrees(abs(plan.turn_angle)):.0f} deg")
    if np.isfinite(plan.stop_time) and plan.stop_time <= duration:
        parts.append(f"stops {plan.stop_hold:.1f} s")
    return ", ".join(parts)
