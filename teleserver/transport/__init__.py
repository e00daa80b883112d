"""Zenoh sessions and the hand-off of Zenoh samples (received on Zenoh's threads) to the server's loops."""
