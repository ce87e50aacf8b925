"""The networks: vocabulary and sequence layout, κ–a action tokens, VQ-VAE BEV tokenizer,
sparse MoE planner, and the PyTorch reference decoder (decode) that the server's loop matches."""
