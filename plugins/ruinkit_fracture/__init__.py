"""ruinkit's fracture processor (in progress)."""
