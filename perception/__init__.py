"""Per-frame, image-only algorithms: floor, vanishing point, obstacles and their backends.

Knows nothing about drives, the store or the viewer.
"""
