"""Analyses that need no trained model: the paper's localization potential (:mod:`pipelines.analysis.localization`)."""
