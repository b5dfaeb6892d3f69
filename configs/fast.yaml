# Quick previews: smaller images and fewer tie points. Overrides only.
features:
  max_image_size_px: 1024
  max_num_features: 4096
match:
  max_num_matches: 8192
undistort:
  max_image_size_px: 640
depth:
  num_sources: 4
  coarse_iterations: 2
texture:
  target_faces: 20000
