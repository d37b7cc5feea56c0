"""sfcli's pipeline: core (config, stores, contract), data, model, evaluation, one module per stage, synth."""

__version__ = "0.1.0"
