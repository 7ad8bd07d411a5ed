"""Scans from maps: scanner models, exact raycasting (with its compiled kernel), free-space
pose sampling, sensor effects, dataset synthesis, the dataset directory and its preview."""
