"""sfcli-runtime: an ``sfcli export`` folder's streaming detector run by ONNX Runtime, with numpy on the host and
no torch (``Runtime(folder).step(frame)`` -> boxes; ``sfcli-runtime detect`` over an ingest store's split)."""
from sfcli_runtime.loop import PHASES, Detection, Frame, Runtime
from sfcli_runtime.model import FORMAT, Refused

__version__ = "0.1.0"
__all__ = ["FORMAT", "PHASES", "Detection", "Frame", "Refused", "Runtime"]
