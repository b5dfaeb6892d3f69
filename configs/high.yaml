# Best quality, slower: full-size extraction up to 3200 px and guided matching. Overrides only.
features:
  max_image_size_px: 3200
  max_num_features: 16384
match:
  guided_matching: true
undistort:
  max_image_size_px: 1600
depth:
  coarse_iterations: 4
  fine_iterations: 2
