"""ruinkit's trees processor (in progress)."""
