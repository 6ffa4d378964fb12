"""Talking to the cell: Zenoh sessions, the inbox, decoding, axes, ROS 2 keys, publishing, the live view."""
