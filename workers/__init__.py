"""Numerics (pure functions, no I/O) and, later, the Zenoh worker process."""
