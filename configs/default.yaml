# The default preset: the dataclass defaults in mvs_cli/config.py apply; overrides only.
features: {}
match: {}
sfm: {}
undistort: {}
depth: {}
