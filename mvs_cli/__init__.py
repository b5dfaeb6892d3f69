"""mvs: photogrammetry from the command line (photos in; cameras, depth maps and a mesh out)."""

# Load order matters: when pycolmap's extension is loaded before Pillow's imaging core, the
# first PNG that Pillow or OpenCV writes aborts the process ("free(): invalid pointer" in
# deflateEnd: the wheels bundle different zlib builds). Loading Pillow first avoids it, so it
# happens here, before any module of ours can import pycolmap.
import PIL.Image  # noqa: F401

__version__ = "0.1.0"
