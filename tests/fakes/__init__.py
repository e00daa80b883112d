"""Test doubles of the hardware: a simulated Inspire hand on a pseudo-terminal and a fake xArm SDK object."""
