"""Numerics: pure functions on arrays and small typed objects, no I/O, no global state.

One module per concept (state-space algebra, H∞ norms, margins, ν-gap, gap tables, scaling,
excitation, ETFE, error bounds, ...).  The worker process and the job adapters that connect
these to the wire formats live in :mod:`ccert.workers.runtime`.
"""
