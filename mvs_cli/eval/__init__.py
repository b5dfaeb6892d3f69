"""Evaluation against ground truth and references: sfm (alignment, metrics, report), depth maps,
two-view stereo (Middlebury), meshes, and workspaces of ground-truth depth. The stages import
nothing from here; evaluation may run stages."""
