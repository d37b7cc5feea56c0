"""Data: nuScenes vocabulary and tables, the ingest reader, datasets of both phases, augmentation, the rig."""
