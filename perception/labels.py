"""The one label enum shared by perception, fusion, the store and the viewer."""

from __future__ import annotations

from enum import IntEnum


class Label(IntEnum):
    """Semantic label of a pixel, vertex or point (stored as ``uint8``).

    ``PICTURE`` is a flat thing on a wall (a poster, a painting): it looks like an object in an
    image but is not an obstacle. Fusion maps ``CEILING`` and ``PICTURE`` to ``OTHER``/``WALL``
    where it only keeps floor / wall / obstacle / other.
    """

    OTHER = 0
    FLOOR = 1
    WALL = 2
    CEILING = 3
    OBSTACLE = 4
    PICTURE = 5


#: Display colours (RGB, 0..255) used by every layer that colours by label. Floor, wall, obstacle
#: and other stay apart for colour-blind eyes too: at least 32 CIE Lab units between any two of
#: them under simulated deuteranopia, protanopia and tritanopia (Machado 2009; the earlier green
#: (60, 180, 75) and red (230, 60, 50) were 14 apart for deuteranopes).
LABEL_COLORS: dict[Label, tuple[int, int, int]] = {
    Label.OTHER: (128, 128, 128),
    Label.FLOOR: (160, 220, 120),
    Label.WALL: (70, 130, 220),
    Label.CEILING: (200, 200, 210),
    Label.OBSTACLE: (200, 40, 40),
    Label.PICTURE: (240, 200, 40),
}
