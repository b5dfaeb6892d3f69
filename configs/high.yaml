# More detail, slower: larger depth maps, more PatchMatch iterations. Overrides only.
# Measured on fountain-P11 (BENCHMARKS.md, "Presets"): larger features (3200 px, 16384 per
# image) cost 1.8x the extraction time and 2.2x its memory and gave the same poses (0.238
# against 0.237 deg), and guided matching took 21x the matching time and 18x its memory for
# the same poses, so neither is here; the orientation is the default preset's.
undistort:
  max_image_size_px: 1600
depth:
  coarse_iterations: 4
  fine_iterations: 2
