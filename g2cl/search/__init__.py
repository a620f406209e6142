"""Search: what is searched (the gallery of an index or a saved one) and what searches (the
queries), exact and approximate retrieval, the retrieval metrics, and positions from a ranking."""
