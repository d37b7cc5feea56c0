"""Road layout and ego motion of one synthetic scene.

Everything is in the global frame (x, y metres, ground at z = 0). A road is a centreline :class:`Path`
(straight, optional arc of 30-90 degrees, straight) with a :class:`CrossSection`; lanes, sidewalks and
the ego's own lane are offset copies of the centreline (``d`` > 0 is left of the driving direction).
Traffic keeps right: the forward lanes have ``d < 0``, the oncoming ones ``d > 0``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.core.config import SynthConfig

KEYFRAME_DT = 0.5  # s between keyframes (2 Hz)
DS = 0.5          # centreline sampling step (m)
LEAD_IN = 80.0    # road before the ego's start (m)
TRAIL = 120.0     # road after the ego's end (m)
EXTEND = 400.0    # straight extension of traffic paths beyond the drawn road (m)


_PURPOSE = {"plan": 1, "layout": 2, "objects": 3, "materials": 4, "ground": 5, "sun": 6}


def scene_rng(cfg: SynthConfig, scene: int, purpose: str) -> np.random.Generator:
    """The random stream of one purpose in one scene."""
    return np.random.default_rng([cfg.seed, scene, _PURPOSE[purpose]])


@dataclass(frozen=True)
class Path:
    """A polyline with cumulative length; positions are looked up by distance along it."""

    xy: np.ndarray        # P x 2 vertices (global metres)
    length: np.ndarray    # P cumulative length at each vertex
    heading: np.ndarray   # P unwrapped tangent direction at each vertex (radians)

    @staticmethod
    def from_points(xy: np.ndarray) -> Path:
        """Build from P x 2 vertices (P >= 2, no repeated points)."""
        xy = np.asarray(xy, dtype=np.float64)
        seg = np.diff(xy, axis=0)
        length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        inner = (seg_heading[1:] + seg_heading[:-1]) / 2
        heading = np.concatenate([seg_heading[:1], inner, seg_heading[-1:]])
        return Path(xy, length, heading)

    @property
    def total(self) -> float:
        return float(self.length[-1])

    def at(self, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances ``[...]`` along the path (clamped to its ends) -> positions ``[..., 2]``, headings ``[...]``."""
        dist = np.asarray(dist, dtype=np.float64)
        x = np.interp(dist, self.length, self.xy[:, 0])
        y = np.interp(dist, self.length, self.xy[:, 1])
        return np.stack([x, y], -1), np.interp(dist, self.length, self.heading)

    def offset(self, d: float) -> Path:
        """The parallel path at lateral offset ``d`` (left positive); vertex i stays abeam of vertex i."""
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], -1)
        return Path.from_points(self.xy + d * normal)

    def reversed(self) -> Path:
        """The same path driven the other way."""
        return Path.from_points(self.xy[::-1])

    def extended(self, extra: float) -> Path:
        """The path with straight extensions of ``extra`` metres at both ends (for traffic leaving the map)."""
        h0, h1 = self.heading[0], self.heading[-1]
        head = self.xy[0] - extra * np.array([np.cos(h0), np.sin(h0)])
        tail = self.xy[-1] + extra * np.array([np.cos(h1), np.sin(h1)])
        return Path.from_points(np.concatenate([head[None], self.xy, tail[None]]))


@dataclass(frozen=True)
class CrossSection:
    """Widths across the road, the same on both sides (m)."""

    lanes: int            # travel lanes per direction
    lane_width: float
    parking: float        # parking strip between the outer lane and the kerb
    sidewalk: float

    @property
    def carriageway(self) -> float:
        """Half width of the travel lanes."""
        return self.lanes * self.lane_width

    @property
    def half_road(self) -> float:
        """Centreline to kerb."""
        return self.carriageway + self.parking

    @property
    def half_width(self) -> float:
        """Centreline to the back of the sidewalk."""
        return self.half_road + self.sidewalk

    def lane_centre(self, lane: int, side: int) -> float:
        """Offset of travel lane ``lane`` (0 = next to the centreline) on ``side`` (-1 right/forward, +1 left)."""
        return side * (lane + 0.5) * self.lane_width


@dataclass(frozen=True)
class Turn:
    start: float          # centreline distance where the arc begins
    angle: float          # signed turn angle (radians, > 0 left)
    radius: float         # centreline radius (m)


def centreline(start_xy: np.ndarray, start_heading: float, length: float, turn: Turn | None) -> Path:
    """Straight road of ``length`` metres, with one circular arc if ``turn`` is given."""
    s = np.arange(0.0, length + DS, DS)
    curvature = np.zeros_like(s)
    if turn is not None:
        arc = (s >= turn.start) & (s < turn.start + abs(turn.angle) * turn.radius)
        curvature[arc] = np.sign(turn.angle) / turn.radius
    heading = start_heading + np.concatenate([[0.0], np.cumsum((curvature[1:] + curvature[:-1]) / 2 * DS)])
    mid = (heading[1:] + heading[:-1]) / 2
    steps = DS * np.stack([np.cos(mid), np.sin(mid)], -1)
    xy = np.asarray(start_xy, dtype=np.float64) + np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
    return Path.from_points(xy)


# ----------------------------------------------------------------------------- ego motion
@dataclass(frozen=True)
class SpeedProfile:
    """Piecewise-linear ego speed over time (s -> m/s) and its integral, the distance driven."""

    knots_t: np.ndarray
    knots_v: np.ndarray

    def speed(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.knots_t, self.knots_v)

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Distance driven since t = 0 (exact integral of the piecewise-linear speed)."""
        return self._integral(np.asarray(t, dtype=np.float64)) - self._integral(np.zeros(()))

    def _integral(self, t: np.ndarray) -> np.ndarray:
        """Distance driven since the first knot."""
        kt, kv = self.knots_t, self.knots_v
        cum = np.concatenate([[0.0], np.cumsum(np.diff(kt) * (kv[1:] + kv[:-1]) / 2)])
        i = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
        dt = t - kt[i]
        acc = (kv[i + 1] - kv[i]) / (kt[i + 1] - kt[i])
        return cum[i] + kv[i] * dt + 0.5 * acc * dt * dt


@dataclass(frozen=True)
class Plan:
    """The random choices that shape a scene's road and ego motion."""

    cruise: float             # ego cruise speed (m/s)
    turn_angle: float         # signed (radians), 0 for none
    turn_radius: float        # centreline radius (m)
    turn_speed: float         # ego speed through the arc
    turn_time: float          # time the arc begins (s), inf for none
    stop_time: float          # time the ego comes to rest, inf for none
    stop_hold: float          # seconds at rest


def plan_scene(rng: np.random.Generator, duration: float, speed_min: float, speed_max: float,
               turn_prob: float, stop_prob: float, ego_offset: float) -> Plan:
    """Draw cruise speed, an optional turn (30-90 deg) and an optional stop, one after the other."""
    cruise = float(rng.uniform(speed_min, speed_max))
    has_turn, has_stop = bool(rng.random() < turn_prob), bool(rng.random() < stop_prob)
    angle = float(np.deg2rad(rng.uniform(30, 90)) * rng.choice([-1, 1])) if has_turn else 0.0
    radius = float(rng.uniform(18.0, 32.0))
    lane_radius = radius - np.sign(angle) * ego_offset
    turn_speed = float(min(cruise, np.sqrt(2.5 * lane_radius)))
    hold = float(rng.uniform(1.5, 4.0))
    slow, fast = (cruise - turn_speed) / 2.0, (cruise - turn_speed) / 1.5
    turn_len = slow + abs(angle) * lane_radius / turn_speed + fast + 1.0
    stop_len = cruise / 2.5 + hold + cruise / 1.5 + 1.0
    first = float(rng.uniform(0.2, max(0.25, 0.4 * duration)))
    turn_first = bool(rng.random() < 0.5) or not has_stop
    turn_start = first if turn_first else first + stop_len
    stop_start = first + turn_len if (turn_first and has_turn) else first
    turn_time = turn_start + slow if has_turn else np.inf
    stop_time = stop_start + cruise / 2.5 if has_stop else np.inf
    return Plan(cruise, angle, radius, turn_speed, turn_time, stop_time, hold)


def speed_profile(plan: Plan, ego_arc_length: float) -> SpeedProfile:
    """Knots: cruise; slow to the turn speed before the arc and hold it along it; brake, wait, pull away."""
    knots = [(-5.0, plan.cruise), (1e6, plan.cruise)]
    v = plan.cruise
    if np.isfinite(plan.turn_time):
        vt = plan.turn_speed
        arc_t = ego_arc_length / max(vt, 0.1)
        t0 = plan.turn_time
        knots += [(t0 - (v - vt) / 2.0 - 1e-3, v), (t0, vt), (t0 + arc_t, vt), (t0 + arc_t + (v - vt) / 1.5 + 1e-3, v)]
    if np.isfinite(plan.stop_time):
        t0 = plan.stop_time
        knots += [(t0 - v / 2.5, v), (t0, 0.0), (t0 + plan.stop_hold, 0.0), (t0 + plan.stop_hold + v / 1.5, v)]
    knots.sort()
    t = np.array([k[0] for k in knots])
    keep = np.concatenate([[True], np.diff(t) > 1e-6])
    return SpeedProfile(t[keep], np.array([k[1] for k in knots])[keep])


@dataclass(frozen=True)
class Route:
    """A scene's road and ego motion (drawn before anything is placed)."""

    section: CrossSection
    ego_offset: float          # lateral offset of the ego lane (m, < 0)
    plan: Plan
    profile: SpeedProfile
    turn: Turn | None
    main: Path                 # centreline, not yet shifted into the map window
    travelled: float           # ego distance driven until one second after the last keyframe (m)


def plan_route(cfg: SynthConfig, scene: int) -> Route:
    """Cross-section, ego lane, speed profile (turn, stop) and centreline of scene ``scene``."""
    rng = scene_rng(cfg, scene, "plan")
    section = CrossSection(lanes=int(rng.integers(1, 3)), lane_width=float(rng.uniform(3.0, 3.7)),
                           parking=float(rng.uniform(2.2, 2.7)), sidewalk=float(rng.uniform(2.8, 5.0)))
    ego_d = section.lane_centre(int(rng.integers(section.lanes)), -1)
    duration = (cfg.keyframes - 1) * KEYFRAME_DT
    plan = plan_scene(rng, duration, cfg.speed_min, cfg.speed_max, cfg.turn_prob, cfg.stop_prob, ego_d)
    lane_radius = plan.turn_radius - np.sign(plan.turn_angle) * ego_d
    profile = speed_profile(plan, abs(plan.turn_angle) * lane_radius)
    travelled = float(profile.distance(np.array(duration + 1.0)))
    turn = None
    if plan.turn_angle != 0.0 and np.isfinite(plan.turn_time):
        turn = Turn(LEAD_IN + float(profile.distance(np.array(plan.turn_time))), plan.turn_angle, plan.turn_radius)
    length = LEAD_IN + travelled + TRAIL + (abs(plan.turn_angle) * plan.turn_radius if turn else 0.0)
    main = centreline(np.zeros(2), float(rng.uniform(-np.pi, np.pi)), length, turn)
    return Route(section, ego_d, plan, profile, turn, main, travelled)
