"""Positioning: localising images, registration below the grid, and tracking flights over
the location graph."""
