"""Plumbing shared by every layer: one-line user errors, config reads, atomic checkpoints, statistics."""
