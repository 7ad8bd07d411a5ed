"""Recordings: ROS bags (the only code in mapkit that imports rosbags, inside its functions) and
the simulator that writes recorded drives with ground truth.

Imports point one way, down this list:

* :mod:`~mapkit.recordings.bagfile`: opening a bag (its kind, one-line errors), its messages,
  LaserScan topics and metadata (rosbag2 ``custom_data``);
* :mod:`~mapkit.recordings.tftree`: fixed transforms and ``/tf`` chains;
* :mod:`~mapkit.recordings.laserscans`: the scanner model and every scan of a topic;
* :mod:`~mapkit.recordings.trajectories`: pose topics, ``/tf`` trajectories, the ground truth
  and which map's frame it is in;
* :mod:`~mapkit.recordings.writer`: writing a run as a bare MCAP file;
* :mod:`~mapkit.recordings.simulate`: ``mapkit simulate``, which drives and writes one.

(Not ``scans`` or ``groundtruth``: :mod:`mapkit.scans` makes synthetic scans and
:mod:`mapkit.evaluate.groundtruth` associates ground truth with scans.)
"""
