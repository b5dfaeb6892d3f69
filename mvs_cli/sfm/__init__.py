"""Orientation: our incremental structure from motion (``native``) and helpers shared with the
``pycolmap`` reference engine."""
