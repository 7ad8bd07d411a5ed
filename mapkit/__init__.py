"""mapkit: stateless robot localization from one 2D LiDAR scan in a known map.

The core (maps, geometry, cleaning, and later sampling, raycasting and datasets) depends on
numpy and OpenCV only; training (``mapkit.train``) adds torch, evaluation
(``mapkit.evaluate``) adds rosbags and matplotlib.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mapkit")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
