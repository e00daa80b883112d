"""Operator-side programs (`teleclient`): headset and glove sources and the glove sink, talking to the server over
Zenoh. Empty until the teleoperation-core issue lands."""
