"""ruinkit's trees processor: trees grow about their base, vegetation takes the ground back.

Entry point ``trees = "ruinkit_trees:TreesProcessor"``; see docs/trees.md.
"""

from ruinkit_trees.processor import TreesProcessor

__all__ = ["TreesProcessor"]
