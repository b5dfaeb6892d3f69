"""Depth-map fusion into a TSDF volume (:mod:`~mvs_cli.fusion.volume`), meshing
(:mod:`~mvs_cli.fusion.meshing`) and the region and memory planning they share
(:mod:`~mvs_cli.fusion.plan`). open3d is imported only where a volume is built or read."""
