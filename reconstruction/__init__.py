"""Multi-frame geometry: frame extraction, SfM, alignment, dense depth, fusion, change detection.

Knows nothing about the database or the viewer.
"""
