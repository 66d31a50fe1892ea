"""Versioned wire and file formats: the one definition of each (DESIGN §4)."""
