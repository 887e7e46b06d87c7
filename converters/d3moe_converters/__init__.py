"""Converters from NAVSIM/OpenScene logs and ROS bags to the d3moe MCAP log contract."""
