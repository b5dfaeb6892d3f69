"""mvs: photogrammetry from the command line (photos in; cameras, depth maps and a mesh out)."""

__version__ = "0.1.0"
