"""sfcli's pipeline: stages, model, geometry, stores and metrics."""
from importlib.resources import files as _files

__version__ = "0.1.0"


def rig_path() -> str:
    """Path of the embedded nuScenes rig calibration (``data/nuscenes_rig.json``)."""
    return str(_files("pipelines") / "data" / "nuscenes_rig.json")
