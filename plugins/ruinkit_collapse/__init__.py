"""ruinkit's collapse processor (in progress)."""
