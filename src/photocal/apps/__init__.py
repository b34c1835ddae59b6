"""Applications of a calibrated camera: virtual object insertion, ..."""
