"""Evaluation as DenseUAV defines it, with registration and flights, and what it writes."""
