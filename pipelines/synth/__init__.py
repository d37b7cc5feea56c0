"""``sfcli synth``: a procedurally rendered street world written as a nuScenes-format dataset.

- :func:`pipelines.synth.writer.generate` writes the dataset (13 tables, JPEGs, LIDAR_TOP point clouds, maps,
  ``splits.json``);
- :func:`pipelines.synth.preview.write_preview` draws a contact sheet of one keyframe from the written files;
- :func:`pipelines.synth.render.render_camera` renders what a camera sees (the tests re-render the exact depth
  map of a written keyframe from the seed with it);
- :func:`pipelines.synth.world.build_world` gives the scene itself (roads, ego motion, objects).

The package imports none of its modules, so they import each other without a cycle through it.
"""
