"""Vectorised device blocks (one block per device type, thesis §A.2.1)."""
