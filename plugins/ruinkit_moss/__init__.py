"""ruinkit's moss processor (in progress)."""
