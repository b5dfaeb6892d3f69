"""File formats, read and written: PLY (streamed), PFM, Middlebury calibration, PNG streaming,
COLMAP models and databases, and our depth maps. No pipeline logic here."""
