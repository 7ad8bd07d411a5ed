"""mapkit.train: the pose network and its training loop (builds on the mapkit core; imports torch)."""
