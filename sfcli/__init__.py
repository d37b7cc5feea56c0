"""sfcli: the command line of the SOLOFusion pipeline (see ``sfcli --help``)."""
from pipelines import __version__

__all__ = ["__version__"]
