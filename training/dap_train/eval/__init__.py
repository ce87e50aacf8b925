"""Evaluation: open-loop metrics of planned trajectories against scene-shard ground truth."""
