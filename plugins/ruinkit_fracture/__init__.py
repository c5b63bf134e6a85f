"""ruinkit's fracture processor: shell and volume Voronoi fracture of building parts.

See ``docs/fracture.md`` for what it writes and its parameters.
"""

from .processor import FractureProcessor, fragments_path

__all__ = ["FractureProcessor", "fragments_path"]
