"""Baselines evaluated with the same protocol as the model."""
