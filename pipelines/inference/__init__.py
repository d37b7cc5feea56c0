"""Running a trained detector as it would be deployed: frame by frame (:mod:`pipelines.inference.streaming`)."""
