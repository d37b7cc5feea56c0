"""``sfcli synth``: a procedurally rendered street world written as a nuScenes-format dataset.

- :func:`generate` writes the dataset (13 tables, JPEGs, LIDAR_TOP point clouds, maps, ``splits.json``);
- :func:`write_preview` draws a contact sheet of one keyframe from the written files;
- :func:`render_depth` re-renders the exact depth map a camera saw (the world is rebuilt from the seed);
- :func:`build_world` gives the scene itself (roads, ego motion, objects) for tests and tools.
"""
from pipelines.synth.preview import write_preview
from pipelines.synth.render import render_depth
from pipelines.synth.tables import generate
from pipelines.synth.world import build_world

__all__ = ["generate", "write_preview", "render_depth", "build_world"]
