"""Occupancy maps: map_server I/O, map facts, the apartment generator, SLAM-like degradation,
the cleaning pipeline with its steps, and map pictures. Imports numpy and OpenCV only."""
