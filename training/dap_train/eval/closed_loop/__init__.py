"""Closed-loop evaluation of planners on highway-env (docs/CLOSED_LOOP.md)."""
