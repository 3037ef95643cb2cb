"""Vectorised device blocks (one block per device type, spec A section 1.2)."""
