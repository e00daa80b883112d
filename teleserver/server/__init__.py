"""The teleoperation server: one asyncio process holding the twin, the driver, arbitration and the Zenoh I/O."""
