"""Camera calibration from checkerboard images (README.md)."""
