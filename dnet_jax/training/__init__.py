"""Training: state and optimiser, the sharded step, the loop, checkpoints, logs."""
