"""Object shapes: per-class size priors, sub-box templates and surface materials.

A template is a list of axis-aligned parts in the object's own frame, normalised so that their union is
exactly the unit box (x = length in [-0.5, 0.5], y = width in [-0.5, 0.5], z = height in [0, 1]); scaled by
an instance's (w, l, h) the union is the tight annotation box. Each part names a material slot that an
instance fills with a colour (see :func:`materials`).

World versions (``[synth] world``): 1 is the world as first written; 2 (the default) adds, per class, the
front/back cues its real counterpart has (:data:`CUES`): vehicles' headlights and red tail lights, a bus's
windscreen, the hair on the back of a person's head. Classes, sizes, layouts, motion, colours and noise are the
same in both; a vehicle's lights stand 1.2 % of its length proud of its body, and the box stays tight to the union.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# nuScenes per-class mean sizes (w, l, h) in metres.
SIZE_PRIOR: dict[str, tuple[float, float, float]] = {
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 6.9, 2.8), "bus": (2.9, 11.0, 3.5), "trailer": (2.9, 12.0, 3.9),
    "construction_vehicle": (2.8, 6.4, 3.2), "pedestrian": (0.7, 0.7, 1.8), "motorcycle": (0.8, 2.1, 1.5),
    "bicycle": (0.6, 1.7, 1.3), "traffic_cone": (0.4, 0.4, 1.1), "barrier": (2.5, 0.5, 1.0),
    "wheelchair": (0.75, 1.1, 1.3), "pushable_pullable": (0.6, 0.9, 1.0),
}
SIZE_VARIATION = 0.15   # each of w, l, h drawn within +-15 % of the prior

# Surface kinds the renderer shades differently (render._albedo).
PLAIN, FACADE, CABIN, BUS, STRIPES, FOLIAGE, BRICK = range(7)

# Parts: (x0, x1, y0, y1, z0, z1, slot). Wheels are thin boxes at the sides.
_WHEELS_CAR = [(0.2, 0.42, -0.5, -0.37, 0, 0.36, "tyre"), (0.2, 0.42, 0.37, 0.5, 0, 0.36, "tyre"),
               (-0.4, -0.18, -0.5, -0.37, 0, 0.36, "tyre"), (-0.4, -0.18, 0.37, 0.5, 0, 0.36, "tyre")]
TEMPLATES: dict[str, list[tuple]] = {
    "car": [(-0.5, 0.5, -0.49, 0.49, 0.16, 0.56, "paint"), (-0.3, 0.22, -0.44, 0.44, 0.56, 1.0, "cabin")]
    + _WHEELS_CAR,
    "truck": [(0.24, 0.5, -0.49, 0.49, 0.12, 0.82, "cabin"), (-0.5, 0.22, -0.5, 0.5, 0.22, 1.0, "cargo"),
              (-0.5, 0.5, -0.38, 0.38, 0.1, 0.22, "dark"),
              (0.3, 0.44, -0.5, -0.38, 0, 0.34, "tyre"), (0.3, 0.44, 0.38, 0.5, 0, 0.34, "tyre"),
              (-0.42, -0.2, -0.5, -0.38, 0, 0.34, "tyre"), (-0.42, -0.2, 0.38, 0.5, 0, 0.34, "tyre")],
    "bus": [(-0.5, 0.5, -0.5, 0.5, 0.1, 1.0, "bus"),
            (0.27, 0.37, -0.5, -0.42, 0, 0.3, "tyre"), (0.27, 0.37, 0.42, 0.5, 0, 0.3, "tyre"),
            (-0.36, -0.26, -0.5, -0.42, 0, 0.3, "tyre"), (-0.36, -0.26, 0.42, 0.5, 0, 0.3, "tyre")],
    "trailer": [(-0.5, 0.38, -0.5, 0.5, 0.27, 1.0, "cargo"), (0.38, 0.5, -0.06, 0.06, 0.22, 0.3, "dark"),
                (-0.46, -0.36, -0.48, -0.38, 0, 0.27, "tyre"), (-0.46, -0.36, 0.38, 0.48, 0, 0.27, "tyre"),
                (-0.34, -0.24, -0.48, -0.38, 0, 0.27, "tyre"), (-0.34, -0.24, 0.38, 0.48, 0, 0.27, "tyre"),
                (0.22, 0.26, -0.36, -0.3, 0, 0.27, "metal"), (0.22, 0.26, 0.3, 0.36, 0, 0.27, "metal")],
    "construction_vehicle": [
        (-0.5, 0.2, -0.5, -0.26, 0, 0.22, "tyre"), (-0.5, 0.2, 0.26, 0.5, 0, 0.22, "tyre"),
        (-0.48, 0.15, -0.45, 0.45, 0.22, 0.55, "paint"), (-0.2, 0.12, -0.42, 0.12, 0.55, 1.0, "cabin"),
        (-0.5, -0.36, -0.42, 0.42, 0.3, 0.62, "paint"), (0.1, 0.42, -0.08, 0.08, 0.42, 0.78, "paint"),
        (0.36, 0.5, -0.3, 0.3, 0.02, 0.32, "metal")],
    "pedestrian": [(-0.22, 0.22, -0.34, -0.04, 0, 0.48, "cloth2"), (-0.22, 0.22, 0.04, 0.34, 0, 0.48, "cloth2"),
                   (-0.32, 0.32, -0.4, 0.4, 0.46, 0.82, "cloth"), (-0.2, 0.2, -0.5, -0.4, 0.5, 0.8, "cloth"),
                   (-0.2, 0.2, 0.4, 0.5, 0.5, 0.8, "cloth"), (-0.18, 0.18, -0.16, 0.16, 0.84, 1.0, "skin")],
    "pedestrian_walking": [(0.05, 0.5, -0.34, -0.04, 0, 0.48, "cloth2"), (-0.5, -0.05, 0.04, 0.34, 0, 0.48, "cloth2"),
                           (-0.22, 0.22, -0.4, 0.4, 0.46, 0.82, "cloth"), (0.0, 0.3, -0.5, -0.4, 0.5, 0.8, "cloth"),
                           (-0.3, 0.0, 0.4, 0.5, 0.5, 0.8, "cloth"), (-0.14, 0.14, -0.16, 0.16, 0.84, 1.0, "skin")],
    "pedestrian_sitting": [(0.1, 0.5, -0.3, 0.3, 0.28, 0.42, "cloth2"), (0.36, 0.5, -0.3, 0.3, 0, 0.28, "cloth2"),
                           (-0.5, 0.15, -0.4, 0.4, 0.3, 0.78, "cloth"), (-0.22, 0.1, -0.16, 0.16, 0.8, 1.0, "skin")],
    "motorcycle": [(0.2, 0.5, -0.12, 0.12, 0, 0.42, "tyre"), (-0.5, -0.2, -0.12, 0.12, 0, 0.42, "tyre"),
                   (-0.32, 0.3, -0.28, 0.28, 0.28, 0.62, "paint"), (-0.34, 0.02, -0.2, 0.2, 0.62, 0.7, "dark"),
                   (0.16, 0.24, -0.5, 0.5, 0.7, 0.78, "metal"), (0.2, 0.3, -0.2, 0.2, 0.74, 1.0, "glass")],
    "bicycle": [(0.2, 0.5, -0.06, 0.06, 0, 0.62, "tyre"), (-0.5, -0.2, -0.06, 0.06, 0, 0.62, "tyre"),
                (-0.22, 0.28, -0.06, 0.06, 0.3, 0.62, "paint"), (-0.24, -0.08, -0.12, 0.12, 0.66, 0.74, "dark"),
                (0.16, 0.24, -0.5, 0.5, 0.9, 1.0, "metal"), (0.18, 0.22, -0.06, 0.06, 0.6, 0.9, "metal")],
    "rider": [(-0.3, 0.08, -0.4, 0.4, 0.58, 0.86, "cloth"), (-0.22, 0.05, -0.18, 0.18, 0.86, 1.0, "skin"),
              (-0.1, 0.2, -0.3, -0.2, 0.2, 0.6, "cloth2"), (-0.1, 0.2, 0.2, 0.3, 0.2, 0.6, "cloth2")],
    "traffic_cone": [(-0.5, 0.5, -0.5, 0.5, 0, 0.05, "dark"), (-0.36, 0.36, -0.36, 0.36, 0.05, 0.4, "orange"),
                     (-0.26, 0.26, -0.26, 0.26, 0.4, 0.7, "white"), (-0.16, 0.16, -0.16, 0.16, 0.7, 1.0, "orange")],
    "barrier": [(-0.2, 0.2, -0.5, 0.5, 0.3, 1.0, "stripes"), (-0.5, 0.5, -0.46, -0.36, 0, 0.3, "dark"),
                (-0.5, 0.5, 0.36, 0.46, 0, 0.3, "dark")],
    "wheelchair": [(-0.3, 0.2, -0.5, -0.42, 0, 0.55, "tyre"), (-0.3, 0.2, 0.42, 0.5, 0, 0.55, "tyre"),
                   (-0.3, 0.2, -0.4, 0.4, 0.4, 0.48, "dark"), (-0.34, -0.26, -0.4, 0.4, 0.48, 0.78, "dark"),
                   (-0.24, 0.05, -0.3, 0.3, 0.48, 0.86, "cloth"), (-0.05, 0.35, -0.3, 0.3, 0.46, 0.58, "cloth2"),
                   (0.3, 0.5, -0.25, 0.25, 0.08, 0.46, "cloth2"), (-0.16, 0.06, -0.12, 0.12, 0.88, 1.0, "skin")],
    "pushable_pullable": [(-0.38, 0.5, -0.5, 0.5, 0.3, 0.92, "metal"), (-0.5, -0.38, -0.5, 0.5, 0.88, 1.0, "dark"),
                          (-0.34, -0.22, -0.4, 0.4, 0, 0.14, "tyre"), (0.3, 0.42, -0.4, 0.4, 0, 0.14, "tyre")],
    # Unannotated structures.
    "building": [(-0.5, 0.5, -0.5, 0.5, 0, 1.0, "facade")],
    "building_tiered": [(-0.5, 0.5, -0.5, 0.5, 0, 0.62, "facade"), (-0.36, 0.36, -0.32, 0.32, 0.62, 1.0, "facade")],
    "wall": [(-0.5, 0.5, -0.5, 0.5, 0, 1.0, "brick")],
    "lamp_post": [(-0.5, -0.42, -0.5, 0.5, 0, 1.0, "metal"), (-0.5, 0.5, -0.3, 0.3, 0.96, 1.0, "metal"),
                  (0.3, 0.5, -0.5, 0.5, 0.92, 0.96, "light")],
    "tree": [(-0.06, 0.06, -0.06, 0.06, 0, 0.4, "bark"), (-0.5, 0.5, -0.5, 0.5, 0.35, 1.0, "foliage")],
    "bicycle_rack": [(-0.5, 0.5, -0.02, 0.02, 0.5, 0.58, "metal"), (-0.5, -0.48, -0.02, 0.02, 0, 0.5, "metal"),
                     (-0.01, 0.01, -0.02, 0.02, 0, 0.5, "metal"), (0.48, 0.5, -0.02, 0.02, 0, 0.5, "metal")],
}

# World 2: front (+x, the heading) and back cues, appended to the template's parts. Slots named here draw no
# random numbers (fixed materials, no texture offset), so the rest of a world is drawn exactly as in world 1.
WORLD_VERSION = 2
CUE_SLOTS = ("headlight", "taillight", "windscreen", "hair")


def _pair(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, slot: str) -> list[tuple]:
    """A part and its mirror image across the length axis (y -> -y)."""
    return [(x0, x1, y0, y1, z0, z1, slot), (x0, x1, -y1, -y0, z0, z1, slot)]


CUES: dict[str, list[tuple]] = {
    "car": _pair(0.5, 0.512, 0.26, 0.44, 0.36, 0.47, "headlight") + _pair(-0.512, -0.5, 0.3, 0.46, 0.4, 0.52,
                                                                            "taillight"),
    "truck": _pair(0.5, 0.512, 0.3, 0.45, 0.14, 0.24, "headlight") + _pair(-0.512, -0.5, 0.34, 0.48, 0.24, 0.32,
                                                                             "taillight"),
    "bus": [(0.5, 0.508, -0.46, 0.46, 0.32, 0.92, "windscreen")] + _pair(0.5, 0.512, 0.3, 0.44, 0.13, 0.22, "headlight")
    + _pair(-0.512, -0.5, 0.32, 0.46, 0.14, 0.3, "taillight"),
    "trailer": _pair(-0.512, -0.5, 0.32, 0.46, 0.3, 0.36, "taillight"),
    "motorcycle": [(0.5, 0.512, -0.08, 0.08, 0.62, 0.72, "headlight"), (-0.512, -0.5, -0.07, 0.07, 0.56, 0.64,
                                                                          "taillight")],
    "bicycle": [(0.5, 0.512, -0.04, 0.04, 0.6, 0.66, "headlight"), (-0.512, -0.5, -0.04, 0.04, 0.58, 0.64,
                                                                      "taillight")],
    "pedestrian": [(-0.19, 0.0, -0.17, 0.17, 0.85, 0.99, "hair")],
    "pedestrian_walking": [(-0.15, 0.0, -0.17, 0.17, 0.85, 0.99, "hair")],
    "pedestrian_sitting": [(-0.23, -0.06, -0.17, 0.17, 0.81, 0.99, "hair")],
    "rider": [(-0.23, -0.08, -0.19, 0.19, 0.87, 0.995, "hair")],
}

# Templates whose parts already sit where they belong in their box (a rack's box holds its bicycles, a rider
# sits on top of a cycle): not normalised.
_UNNORMALISED = ("lamp_post", "tree", "bicycle_rack", "rider")


def template_parts(name: str, world: int = WORLD_VERSION) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Template ``name`` (with its :data:`CUES` from world 2) -> part boxes lo ``[K, 3]``, hi ``[K, 3]`` in the unit
    box and their slots."""
    rows = TEMPLATES[name] + (CUES.get(name, []) if world >= 2 else [])
    b = np.array([r[:6] for r in rows], dtype=np.float64)
    lo, hi = b[:, [0, 2, 4]], b[:, [1, 3, 5]]
    if name not in _UNNORMALISED:
        u_lo, u_hi = lo.min(0), hi.max(0)
        target_lo, target_hi = np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 1.0])
        scale = (target_hi - target_lo) / (u_hi - u_lo)
        lo, hi = target_lo + (lo - u_lo) * scale, target_lo + (hi - u_lo) * scale
    return lo, hi, [r[6] for r in rows]


def rider_parts(name: str, world: int = WORLD_VERSION) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A cycle template squeezed into the lower 62 % of the box with a rider above (unit box)."""
    lo, hi, slots = template_parts(name, world)
    lo, hi = lo.copy(), hi.copy()
    lo[:, 2] *= 0.62
    hi[:, 2] *= 0.62
    r_lo, r_hi, r_slots = template_parts("rider", world)
    return np.concatenate([lo, r_lo]), np.concatenate([hi, r_hi]), slots + r_slots


# ----------------------------------------------------------------------------- materials
@dataclass(frozen=True)
class Material:
    colour: tuple[float, float, float]   # RGB albedo in [0, 1]
    kind: int                            # PLAIN, FACADE, ...
    scale: float                         # texture feature size (m)
    amp: float                           # texture contrast
    reflect: float                       # LiDAR reflectivity in [0, 1]


_CAR_PAINT = np.array([[0.85, 0.85, 0.84], [0.62, 0.63, 0.65], [0.35, 0.36, 0.38], [0.08, 0.08, 0.09],
                       [0.12, 0.18, 0.38], [0.55, 0.08, 0.07], [0.12, 0.28, 0.16], [0.66, 0.6, 0.48],
                       [0.2, 0.42, 0.62], [0.8, 0.7, 0.2]])
_CLOTH = np.array([[0.1, 0.1, 0.12], [0.2, 0.22, 0.35], [0.5, 0.12, 0.12], [0.75, 0.75, 0.72], [0.3, 0.4, 0.25],
                   [0.55, 0.45, 0.3], [0.15, 0.3, 0.55], [0.6, 0.55, 0.2], [0.35, 0.35, 0.37]])
_SKIN = np.array([[0.85, 0.67, 0.55], [0.62, 0.45, 0.33], [0.4, 0.28, 0.2], [0.92, 0.78, 0.68]])
_FACADE = np.array([[0.72, 0.66, 0.56], [0.6, 0.42, 0.34], [0.78, 0.78, 0.76], [0.5, 0.5, 0.52],
                    [0.42, 0.3, 0.24], [0.82, 0.74, 0.6], [0.55, 0.6, 0.62], [0.68, 0.56, 0.42]])


def _jitter(rng: np.random.Generator, colour: np.ndarray, amount: float = 0.06) -> tuple[float, float, float]:
    c = np.clip(colour * rng.uniform(1 - amount * 2, 1 + amount * 2) + rng.normal(0, amount / 2, 3), 0.02, 0.97)
    return tuple(float(v) for v in c)


def materials(rng: np.random.Generator, category_class: str) -> dict[str, Material]:
    """One instance's material for every slot (random paint, clothing, facade colours)."""
    paint = _CAR_PAINT[rng.integers(len(_CAR_PAINT))]
    if category_class == "construction_vehicle":
        paint = np.array([0.85, 0.62, 0.08]) if rng.random() < 0.8 else np.array([0.8, 0.35, 0.05])
    if category_class == "bus":
        paint = np.array([[0.75, 0.1, 0.1], [0.15, 0.35, 0.7], [0.9, 0.9, 0.88], [0.2, 0.55, 0.3]])[rng.integers(4)]
    cargo = np.array([[0.9, 0.9, 0.9], [0.7, 0.72, 0.75], [0.3, 0.35, 0.5], [0.6, 0.2, 0.15]])[rng.integers(4)]
    return {
        "paint": Material(_jitter(rng, paint), PLAIN, rng.uniform(0.3, 0.8), 0.1, 0.45),
        "cabin": Material(_jitter(rng, paint), CABIN, rng.uniform(0.2, 0.5), 0.12, 0.2),
        "bus": Material(_jitter(rng, paint), BUS, rng.uniform(0.3, 0.7), 0.08, 0.4),
        "cargo": Material(_jitter(rng, cargo), PLAIN, rng.uniform(0.3, 1.0), 0.18, 0.5),
        "glass": Material((0.1, 0.13, 0.16), PLAIN, 0.3, 0.3, 0.08),
        "tyre": Material(_jitter(rng, np.array([0.06, 0.06, 0.06]), 0.02), PLAIN, 0.08, 0.25, 0.1),
        "dark": Material(_jitter(rng, np.array([0.12, 0.12, 0.13]), 0.03), PLAIN, 0.2, 0.2, 0.15),
        "metal": Material(_jitter(rng, np.array([0.55, 0.56, 0.58])), PLAIN, 0.15, 0.15, 0.5),
        "light": Material((0.95, 0.93, 0.85), PLAIN, 0.2, 0.05, 0.6),
        "headlight": Material((0.93, 0.92, 0.86), PLAIN, 0.1, 0.05, 0.85),     # world 2's cues: fixed, no draws
        "taillight": Material((0.72, 0.05, 0.04), PLAIN, 0.1, 0.05, 0.85),
        "windscreen": Material((0.1, 0.13, 0.16), PLAIN, 0.3, 0.3, 0.08),
        "hair": Material((0.09, 0.07, 0.05), PLAIN, 0.05, 0.2, 0.2),
        "cloth": Material(_jitter(rng, _CLOTH[rng.integers(len(_CLOTH))]), PLAIN, 0.06, 0.2, 0.3),
        "cloth2": Material(_jitter(rng, _CLOTH[rng.integers(len(_CLOTH))]), PLAIN, 0.06, 0.2, 0.3),
        "skin": Material(_jitter(rng, _SKIN[rng.integers(len(_SKIN))], 0.03), PLAIN, 0.05, 0.1, 0.3),
        "orange": Material(_jitter(rng, np.array([0.95, 0.35, 0.05]), 0.03), PLAIN, 0.1, 0.08, 0.9),
        "white": Material((0.92, 0.92, 0.9), PLAIN, 0.1, 0.05, 0.95),
        "stripes": Material(_jitter(rng, np.array([0.85, 0.12, 0.1]), 0.03), STRIPES, 0.4, 0.1, 0.8),
        "facade": Material(_jitter(rng, _FACADE[rng.integers(len(_FACADE))], 0.08), FACADE,
                           rng.uniform(2.4, 3.6), rng.uniform(0.1, 0.25), 0.4),
        "brick": Material(_jitter(rng, np.array([0.55, 0.3, 0.22]) if rng.random() < 0.6
                                  else np.array([0.6, 0.6, 0.58]), 0.1), BRICK, 0.25, 0.2, 0.4),
        "bark": Material(_jitter(rng, np.array([0.3, 0.22, 0.15])), PLAIN, 0.1, 0.3, 0.3),
        "foliage": Material(_jitter(rng, np.array([0.2, 0.38, 0.14]), 0.1), FOLIAGE, 0.35, 0.6, 0.35),
    }
