"""ruinkit's ivy processor (in progress)."""
