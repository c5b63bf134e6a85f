"""Names of USD things that ruinkit reads or writes, in one place."""

# Schemas
ROLE_API = "RuinRoleAPI"
DESTRUCTIBLE_API = "RuinDestructibleAPI"
ANCHOR_API = "RuinAnchorAPI"
FRAGMENT_API = "RuinFragmentAPI"
IVY_API = "RuinIvyAPI"
MOSS_API = "RuinMossAPI"
GROWTH_API = "RuinGrowthAPI"

# Attributes
ROLE = "ruin:role"
FRAGMENT_SOURCE = "ruin:fragment:source"
FRAGMENT_ID = "ruin:fragment:id"
FRAGMENT_METHOD = "ruin:fragment:method"
FRAGMENT_VOLUME = "ruin:fragment:volume"
FRAGMENT_ANCHORED = "ruin:fragment:anchored"
FRAGMENT_NEIGHBORS = "ruin:fragment:neighbors"
FRAGMENT_CONTACT_AREAS = "ruin:fragment:contactAreas"
FRAGMENT_BREAK_YEAR = "ruin:fragment:breakYear"

# Layer metadata
LAYER_DATA_KEY = "ruinkit"  # customLayerData dictionary written on every layer

# Roles of prims in a scene (RuinRoleAPI's ruin:role values)
PART_ROLES = ("wall", "floor", "roof", "door", "window", "glass", "column", "stairs", "part")
SMALL_ROLES = ("door", "window", "glass")
SCENE_ROLES = ("building", "ground", "tree", "vegetation", "prop", "ignore") + PART_ROLES
