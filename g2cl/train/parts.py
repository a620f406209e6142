"""The parts of the training loss by name (paper 3.3): the pair-level InfoNCE ``P``, the three
geographic terms ``GS``, ``GU`` and ``GC`` of L_G, and the triplet baselines of Table 4.
Plain names, so a config can be checked without importing torch."""

PAIR_PART = "P"
GEOGRAPHIC_PARTS = ("GS", "GU", "GC")
TRIPLET_PARTS = ("triplet", "hard_triplet")
PARTS = (PAIR_PART, *GEOGRAPHIC_PARTS, *TRIPLET_PARTS)
