"""Coordinator service (HTTP API, database, job queue, scheduler); docs/design.md §4."""
