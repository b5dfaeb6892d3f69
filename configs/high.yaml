# Best quality, slower: extraction up to 3200 px and more tie points, larger depth maps.
# Overrides only. Guided matching is not in it: on fountain-P11 at 1536 px it took 21x the
# matching time (399 s against 19 s) and 18x the memory (5.3 GB against 0.3 GB) for the same
# poses (0.238 against 0.241 deg relative rotation median).
features:
  max_image_size_px: 3200
  max_num_features: 16384
undistort:
  max_image_size_px: 1600
depth:
  coarse_iterations: 4
  fine_iterations: 2
