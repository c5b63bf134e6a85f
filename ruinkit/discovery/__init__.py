"""The pieces behind ``ruinkit.scene.discover``: words of names (``words``), what the geometry
of a prim says (``geometry``) and the roles of a building's parts (``roles``)."""
