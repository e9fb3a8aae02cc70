"""Distributed backends of the structure step (the optional `distributed` extra)."""
