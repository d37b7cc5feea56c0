"""Evaluation: the nuScenes detection metric, decoding, submission files and plots."""
