"""roughlog hardware-in-the-loop harness."""
