"""Calibrated cameras and rigs: calibration from a planar target and the stereo rig with its
rectification (``calibrate``), the camera and rig files (``cameras``), resection of one camera
from known 3D-2D correspondences (``resection``), and two-view stereo of a rectified pair
(``block``, ``twoview``). Independent of the workspace stages; same config, error and file
conventions."""
