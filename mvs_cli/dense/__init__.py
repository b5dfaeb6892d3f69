"""Dense reconstruction: PatchMatch depth maps, their filtering, and their files."""
