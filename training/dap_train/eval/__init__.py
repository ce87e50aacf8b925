"""Evaluation of trained planners: open-loop on logged scenes (open_loop) and closed-loop in the
highway-env simulator (closed_loop)."""
