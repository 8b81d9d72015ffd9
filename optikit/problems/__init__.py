"""Optimisation problems built on the backward model."""
