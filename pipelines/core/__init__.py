"""Core: config, stores, the stage contract, distributed runs, geometry, precision, checkpoints, the training loop."""
