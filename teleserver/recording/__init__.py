"""Demonstration recording: one MCAP file per episode, Foxglove-readable, crash-tolerant."""
