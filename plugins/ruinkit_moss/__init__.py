"""ruinkit's moss processor: coverage that creeps over walls and rubble over the years.

Entry point ``moss = "ruinkit_moss:MossProcessor"``; see docs/moss.md.
"""

from ruinkit_moss.processor import MossProcessor

__all__ = ["MossProcessor"]
