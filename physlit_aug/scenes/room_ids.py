"""The numbering every part of the procedural rooms shares: object ids (the per-pixel
``object_id`` and the index of the material tables; the table is in
:mod:`physlit_aug.scenes.layout`), furniture slots, light anchors and material kinds.
"""

from __future__ import annotations

FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1, WINDOW = range(7)
ROOM_FACES = (FLOOR, CEILING, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1)
"""Object ids of the six faces of the room box."""
FIRST_BOX = 7
"""Object id of box slot 0."""

BOX_SLOTS = (
    "bed_base", "duvet", "headboard", "pillow_left", "pillow_right", "nightstand_left",
    "nightstand_right", "lamp_left", "lamp_right", "wardrobe", "dresser", "desk_top", "rug",
    "ceiling_fixture", "picture",
)
"""Names of the furniture box slots, in slot order (object id ``FIRST_BOX + slot``)."""
NUM_BOXES = len(BOX_SLOTS)
NUM_OBJECTS = FIRST_BOX + NUM_BOXES
SLOT = {name: index for index, name in enumerate(BOX_SLOTS)}

LIGHT_ANCHORS = ("ceiling", "lamp_left", "lamp_right")
"""Where the room's own point lights sit: below the ceiling fixture, above each bedside lamp."""
NUM_LIGHT_ANCHORS = len(LIGHT_ANCHORS)

# Material kinds understood by physlit_aug.scenes.textures.
PAINT, WOOD, STRIPES, TILES, FABRIC, DOTS, WINDOW_PANE, PAINTING = range(8)
MATERIAL_PARAMS = 4
"""Length of the per-object kind-specific parameter vector (see textures.py for each kind)."""
