"""The worker's plumbing, kept apart from the numerics around it.

* :mod:`.worker`: the Zenoh worker process (``python -m ccert.workers.runtime.worker``):
  claim, heartbeat, submit, signals, BLAS pinning;
* :mod:`.jobs`: dispatch of a wire payload (``ccert.schemas.messages``) to the numerics,
  and the campaign job adapters;
* :mod:`.estimate_job`: the ``campaign.estimate`` job and its re-verification.

These modules import ``ccert.schemas``; the numerics modules one level up import neither
``ccert.schemas`` nor ``ccert.service`` (tests/test_imports.py keeps it so).
"""
