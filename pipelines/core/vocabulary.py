"""nuScenes vocabulary shared by synth, ingest, training and eval: categories, attributes, classes.

Everything here mirrors nuscenes-devkit 1.2.0 (``eval/detection/utils.py`` and
``configs/detection_cvpr_2019.json``) and the official v1.0 ``category`` / ``attribute`` /
``visibility`` tables.
"""
from __future__ import annotations

# The ten detection classes, in the devkit's order, and the six CenterPoint task groups.
DETECTION_CLASSES: tuple[str, ...] = (
    "car", "truck", "bus", "trailer", "construction_vehicle",
    "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier",
)
TASK_GROUPS: tuple[tuple[str, ...], ...] = (
    ("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
    ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"),
)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(DETECTION_CLASSES)}

# General category -> detection class, exactly the devkit's ``category_to_detection_name``.
CATEGORY_TO_DETECTION: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
BICYCLE_RACK = "static_object.bicycle_rack"

# The official 23 categories with their v1.0 descriptions (abridged).
CATEGORIES: dict[str, str] = {
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "human.pedestrian.wheelchair": "Wheelchairs.",
    "human.pedestrian.stroller": "Strollers.",
    "human.pedestrian.personal_mobility": "A small electric or self-propelled vehicle.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.construction_worker": "Construction worker.",
    "animal": "All animals.",
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.motorcycle": "Gasoline or electric powered 2-wheeled vehicle.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle.",
    "vehicle.bus.bendy": "Bendy bus subcategory.",
    "vehicle.bus.rigid": "Rigid bus subcategory.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.construction": "Vehicles primarily designed for construction.",
    "vehicle.emergency.ambulance": "All types of ambulances.",
    "vehicle.emergency.police": "All types of police vehicles.",
    "vehicle.trailer": "Any vehicle trailer.",
    "movable_object.barrier": "Temporary road barrier placed in the scene.",
    "movable_object.trafficcone": "All types of traffic cone.",
    "movable_object.pushable_pullable": "Objects that a pedestrian may push or pull.",
    "movable_object.debris": "Movable object that is left on the driveable surface.",
    "static_object.bicycle_rack": "Area or device intended to park or secure the bicycles in a row.",
}

ATTRIBUTES: dict[str, str] = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for a long duration) with no immediate intent to move.",
    "cycle.with_rider": "There is someone riding a bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on a bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
ATTRIBUTE_NAMES: tuple[str, ...] = tuple(ATTRIBUTES)

# visibility token -> level, as in the official table.
VISIBILITY: dict[str, str] = {"1": "v0-40", "2": "v40-60", "3": "v60-80", "4": "v80-100"}

# Evaluation ranges (metres from the ego centre) of detection_cvpr_2019.
CLASS_RANGE: dict[str, float] = {
    "car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
    "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30,
}

MOVING_SPEED = 0.2   # m/s: above it a box is moving (its attribute), for GT written by synth and for detections

# Attribute given to a detection when it is not moving (speed <= 0.2 m/s) / when it is moving.
DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked", "truck": "vehicle.parked", "bus": "vehicle.moving",
    "trailer": "vehicle.parked", "construction_vehicle": "vehicle.parked",
    "pedestrian": "pedestrian.standing", "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider", "traffic_cone": "", "barrier": "",
}
MOVING_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.moving", "truck": "vehicle.moving", "bus": "vehicle.moving",
    "trailer": "vehicle.moving", "construction_vehicle": "vehicle.moving",
    "pedestrian": "pedestrian.moving", "motorcycle": "cycle.with_rider",
    "bicycle": "cycle.with_rider", "traffic_cone": "", "barrier": "",
}

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
# The six cameras as they sit around the car, front row then back row, each left to right (contact sheets, and the
# order in which tests and benchmarks take the first n cameras of the rig).
CAMERA_LAYOUT: tuple[tuple[str, ...], tuple[str, ...]] = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
                                                          ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
LIDAR = "LIDAR_TOP"
