"""Recordings: ROS bags (the only code in mapkit that imports rosbags) and the simulator
that writes recorded drives with ground truth."""
