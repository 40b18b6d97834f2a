"""The occupancy model: fusion (Frame -> sparse input), the network, losses, checkpoints, the predictor and training."""
