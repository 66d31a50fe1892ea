"""Versioned wire and file formats: the one definition of each (docs/design.md §4)."""
