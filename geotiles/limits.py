"""Upper bounds of the size options, in one place: past them a value is a typo, not a plan.

They keep one mistyped number from allocating tens of gigabytes before anything is checked.
The plan-size checks of the commands compare the work with the free disk besides.
"""

MAX_TILE_PX = 4096  # a 4096 px RGB tile is 48 MiB decoded
MAX_SCALES = 12
MAX_VIEW_PX = 4096  # side of a simulated UAV view
MAX_IMAGE_SIZE = 2048  # network input side (ConvNeXt-T is trained at 224-384)
MAX_VIEWS_PER_ALTITUDE = 100
MAX_ALTITUDE_M = 10_000.0
# A plan past this many tiles or views is a typo (a spacing of 0.001 m) until --force.
MAX_PLANNED_TILES = 20_000_000
