"""Object shapes: per-class size priors, sub-box templates and surface materials.

A template is a list of axis-aligned parts in the object's own frame, normalised so that their union is
exactly the unit box (x = length in [-0.5, 0.5], y = width in [-0.5, 0.5], z = height in [0, 1]); scaled by
an instance's (w, l, h) the union is the tight annotation box. Each part names a material slot that an
instance fills with a colour (see :func:`materials`).

A part may also lose the wedge above a sloped plane at its front or back top edge (a chamfer, :data:`CHAMFERS`):
a raked windscreen, a bonnet, a tapered cab. The part is then the box cut by that plane, and the union's box is
unchanged (a chamfer only removes volume inside it).

World versions (``[synth] world``): 1 is the world as first written; 2 adds, per class, small front/back cues
(:data:`CUES`): vehicles' headlights and red tail lights painted on, a bus's windscreen, the hair on the back of a
person's head. 3 (the default) gives each class the front and back its real counterpart has (:data:`CUES3`,
:data:`CHAMFERS`): lamps that emit light (white in front, red behind) wrapped round the corners, a raked windscreen
against a steeper rear window, a sloping bonnet against a short boot, a grille and number plates; a truck's raked
cab, a bus's destination sign against its rear engine panel, a trailer's rear guard, a construction vehicle's lit
cab against its striped counterweight, cycles' lamps, and people's feet pointing forward. Classes, sizes, layouts,
motion, colours and noise are the same in every version, and so is every random draw: cue parts draw nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

# nuScenes per-class mean sizes (w, l, h) in metres.
SIZE_PRIOR: dict[str, tuple[float, float, float]] = {
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 6.9, 2.8), "bus": (2.9, 11.0, 3.5), "trailer": (2.9, 12.0, 3.9),
    "construction_vehicle": (2.8, 6.4, 3.2), "pedestrian": (0.7, 0.7, 1.8), "motorcycle": (0.8, 2.1, 1.5),
    "bicycle": (0.6, 1.7, 1.3), "traffic_cone": (0.4, 0.4, 1.1), "barrier": (2.5, 0.5, 1.0),
    "wheelchair": (0.75, 1.1, 1.3), "pushable_pullable": (0.6, 0.9, 1.0),
}
SIZE_VARIATION = 0.15   # each of w, l, h drawn within +-15 % of the prior

# Surface kinds the renderer shades differently (render._albedo); from LAMP on, world 3's: lamps emit, and the
# glossy kinds' glass (a cabin's, a bus's, a screen) also reflects the sky.
PLAIN, FACADE, CABIN, BUS, STRIPES, FOLIAGE, BRICK, LAMP, GLOSSY_CABIN, GLOSSY_BUS, SCREEN = range(11)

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

# World 2: front (+x, the heading) and back cues, appended to the template's parts. Cue parts draw no random
# numbers (fixed materials, no texture offset), so the rest of a world is drawn exactly as in world 1.
WORLD_VERSION = 3
WORLDS = (1, 2, 3)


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

# World 3: each class's front and back as its real counterpart's (+x is the heading), appended to the template's
# parts in place of world 2's cues; like those they draw no random numbers.
CUES3: dict[str, list[tuple]] = {
    "car": _pair(0.46, 0.512, 0.27, 0.495, 0.38, 0.46, "headlamp") + [
        (0.5, 0.508, -0.22, 0.22, 0.22, 0.37, "grille"), (0.5, 0.514, -0.1, 0.1, 0.2, 0.27, "plate"),
        (-0.512, -0.5, -0.1, 0.1, 0.3, 0.37, "plate")] + _pair(-0.512, -0.47, 0.27, 0.495, 0.4, 0.5, "taillamp"),
    "truck": _pair(0.46, 0.512, 0.28, 0.495, 0.16, 0.26, "headlamp") + [
        (0.5, 0.508, -0.24, 0.24, 0.2, 0.5, "grille"), (0.5, 0.514, -0.08, 0.08, 0.13, 0.19, "plate")]
    + _pair(-0.512, -0.47, 0.26, 0.44, 0.13, 0.21, "taillamp") + _pair(-0.506, -0.5, 0.02, 0.05, 0.26, 0.96, "metal"),
    "bus": [(0.5, 0.508, -0.46, 0.46, 0.32, 0.84, "screen"), (0.5, 0.512, -0.4, 0.4, 0.86, 0.95, "sign"),
            (0.5, 0.508, -0.12, 0.12, 0.12, 0.2, "plate"), (-0.512, -0.5, -0.4, 0.4, 0.14, 0.42, "grille"),
            (-0.508, -0.5, -0.34, 0.34, 0.62, 0.86, "screen")]
    + _pair(0.5, 0.512, 0.28, 0.46, 0.12, 0.22, "headlamp") + _pair(-0.512, -0.5, 0.34, 0.47, 0.14, 0.4, "taillamp"),
    "trailer": [(-0.512, -0.48, -0.46, 0.46, 0.1, 0.15, "metal")] + _pair(-0.512, -0.5, 0.3, 0.46, 0.28, 0.36,
                                                                        "taillamp")
    + _pair(-0.506, -0.5, 0.02, 0.05, 0.3, 0.97, "metal") + _pair(0.38, 0.392, 0.4, 0.48, 0.93, 0.98, "marker"),
    "construction_vehicle": _pair(0.15, 0.162, 0.26, 0.4, 0.44, 0.52, "headlamp") + [
        (-0.508, -0.5, -0.4, 0.4, 0.34, 0.58, "stripes")] + _pair(-0.512, -0.5, 0.28, 0.4, 0.5, 0.58, "taillamp"),
    "motorcycle": [(0.3, 0.316, -0.08, 0.08, 0.56, 0.7, "headlamp"), (0.26, 0.34, -0.05, 0.05, 0.36, 0.56, "metal"),
                   (-0.36, -0.32, -0.07, 0.07, 0.54, 0.62, "taillamp"), (-0.42, -0.36, -0.06, 0.06, 0.42, 0.52,
                                                                          "plate")],
    "bicycle": [(0.24, 0.26, -0.04, 0.04, 0.78, 0.86, "headlamp"), (0.22, 0.3, -0.03, 0.03, 0.3, 0.62, "metal"),
                (-0.26, -0.24, -0.03, 0.03, 0.58, 0.64, "taillamp")],
    "pedestrian": [(-0.19, 0.02, -0.17, 0.17, 0.85, 0.995, "hair")] + _pair(-0.16, 0.34, 0.06, 0.3, 0.0, 0.06, "shoe"),
    "pedestrian_walking": [(-0.15, 0.0, -0.17, 0.17, 0.85, 0.99, "hair"), (0.3, 0.58, -0.3, -0.08, 0.0, 0.06, "shoe"),
                           (-0.44, -0.16, 0.08, 0.3, 0.0, 0.06, "shoe")],
    "pedestrian_sitting": [(-0.23, -0.06, -0.17, 0.17, 0.81, 0.99, "hair")] + _pair(0.38, 0.6, 0.04, 0.28, 0.0, 0.06,
                                                                                    "shoe"),
    "rider": [(-0.23, -0.08, -0.19, 0.19, 0.87, 0.995, "hair")] + _pair(0.0, 0.22, 0.22, 0.3, 0.62, 0.72, "cloth"),
}

# World 3's sloped faces: template part index -> (front, back) chamfers of its top edge, each (du, dv): the plane
# through the points du of the part's length in from that end on its top and dv of its height down that end
# ((0, 0): none). A car's bonnet and boot, its raked windscreen and steeper rear window; a truck's and a
# construction vehicle's raked cab.
CHAMFERS: dict[str, dict[int, tuple[tuple[float, float], tuple[float, float]]]] = {
    "car": {0: ((0.14, 0.25), (0.05, 0.12)), 1: ((0.42, 1.0), (0.16, 1.0))},
    "truck": {0: ((0.3, 0.3), (0.0, 0.0))},
    "construction_vehicle": {3: ((0.25, 0.35), (0.0, 0.0))},
}
# World 3's base parts whose glass also reflects the sky (same colour and draws as world 2's slot).
GLOSSY_SLOTS = {"cabin": "cabin3", "bus": "bus3"}

# Templates whose parts already sit where they belong in their box (a rack's box holds its bicycles, a rider
# sits on top of a cycle): not normalised.
_UNNORMALISED = ("lamp_post", "tree", "bicycle_rack", "rider")


@dataclass(frozen=True)
class Parts:
    """A template's parts in the unit box: boxes lo / hi ``[K, 3]``, slots, top-edge chamfers ``[K, 2, 2]``
    (front, back; (du, dv) as in :data:`CHAMFERS`) and whether each part draws a texture offset ``[K]``."""

    lo: np.ndarray
    hi: np.ndarray
    slots: list[str]
    chamfers: np.ndarray
    drawn: np.ndarray


def _rows(name: str, world: int) -> tuple[list[tuple], int]:
    """The part rows of ``name`` in ``world`` and how many of them are the template's own (drawn) parts."""
    base = TEMPLATES[name]
    if world >= 3:
        base = [r[:6] + (GLOSSY_SLOTS.get(r[6], r[6]),) for r in base]
        return base + CUES3.get(name, []), len(base)
    return base + (CUES.get(name, []) if world == 2 else []), len(base)


def template_parts(name: str, world: int = WORLD_VERSION) -> Parts:
    """Template ``name`` in world version ``world`` (its cues appended), normalised to the unit box."""
    rows, n_base = _rows(name, world)
    b = np.array([r[:6] for r in rows], dtype=np.float64)
    lo, hi = b[:, [0, 2, 4]], b[:, [1, 3, 5]]
    if name not in _UNNORMALISED:
        u_lo, u_hi = lo.min(0), hi.max(0)
        target_lo, target_hi = np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 1.0])
        scale = (target_hi - target_lo) / (u_hi - u_lo)
        lo, hi = target_lo + (lo - u_lo) * scale, target_lo + (hi - u_lo) * scale
    chamfers = np.zeros((len(rows), 2, 2))
    for k, cut in (CHAMFERS.get(name, {}) if world >= 3 else {}).items():
        chamfers[k] = cut
    return Parts(lo, hi, [r[6] for r in rows], chamfers, np.arange(len(rows)) < n_base)


def rider_parts(name: str, world: int = WORLD_VERSION) -> Parts:
    """A cycle template squeezed into the lower 62 % of the box with a rider above (unit box)."""
    cycle, rider = template_parts(name, world), template_parts("rider", world)
    lo, hi = cycle.lo.copy(), cycle.hi.copy()
    lo[:, 2] *= 0.62
    hi[:, 2] *= 0.62
    return Parts(np.concatenate([lo, rider.lo]), np.concatenate([hi, rider.hi]), cycle.slots + rider.slots,
                 np.concatenate([cycle.chamfers, rider.chamfers]), np.concatenate([cycle.drawn, rider.drawn]))


def chamfer_planes(lo: np.ndarray, hi: np.ndarray, chamfers: np.ndarray) -> np.ndarray:
    """Half-spaces ``[K, 2, 4]`` (unit outward normal n, offset c: inside where n . p <= c) of parts' chamfers
    ``[K, 2, 2]`` for part boxes lo / hi ``[K, 3]`` (any frame with x the length and z up); no chamfer: n = 0,
    c = 1 (always inside)."""
    planes = np.zeros(lo.shape[:1] + (2, 4))
    planes[..., 3] = 1.0
    ext = hi - lo                                                                     # K x 3
    for j, end in enumerate((1.0, -1.0)):
        du, dv = chamfers[:, j, 0], chamfers[:, j, 1]
        cut = (du > 0) & (dv > 0)
        x_end = np.where(end > 0, hi[:, 0], lo[:, 0])
        n = np.stack([end * dv * ext[:, 2], np.zeros(len(lo)), du * ext[:, 0]], 1)  # K x 3, outward
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        c = n[:, 0] * (x_end - end * du * ext[:, 0]) + n[:, 2] * hi[:, 2]             # through (x_end - du L, top)
        planes[cut, j, :3], planes[cut, j, 3] = n[cut], c[cut]
    return planes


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
    mats = {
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
    return mats | _WORLD3 | {"cabin3": replace(mats["cabin"], kind=GLOSSY_CABIN),
                             "bus3": replace(mats["bus"], kind=GLOSSY_BUS)}


# World 3's fixed materials (no draws): lamps emit their colour whatever the light.
_WORLD3 = {
    "headlamp": Material((0.97, 0.96, 0.9), LAMP, 0.1, 0.05, 0.85),
    "taillamp": Material((0.9, 0.07, 0.05), LAMP, 0.1, 0.05, 0.85),
    "marker": Material((0.98, 0.62, 0.1), LAMP, 0.1, 0.05, 0.85),
    "sign": Material((0.98, 0.7, 0.15), LAMP, 0.1, 0.1, 0.6),
    "grille": Material((0.06, 0.06, 0.07), PLAIN, 0.03, 0.6, 0.3),
    "plate": Material((0.9, 0.9, 0.86), PLAIN, 0.05, 0.1, 0.9),
    "screen": Material((0.1, 0.13, 0.16), SCREEN, 0.3, 0.3, 0.08),
    "shoe": Material((0.07, 0.06, 0.06), PLAIN, 0.05, 0.2, 0.2),
}
