"""Test doubles of the hardware: a simulated Inspire hand on a pseudo-terminal and a fake xArm SDK object."""

import time


def wait_until(pred, timeout: float = 30.0, what: str = "condition") -> None:
    """Poll `pred` every 5 ms until it is true, or fail after `timeout` seconds naming `what`. The timeout is a
    generous bound for a loaded machine, never a latency the test checks: a passing test returns at once."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")
