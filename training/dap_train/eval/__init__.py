"""Evaluation of trained planners on logged scenes."""
