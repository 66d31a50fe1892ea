"""Coordinator service (HTTP API, database, job queue, scheduler); see issue 6."""
