"""Training: losses, pure jitted steps, orbax checkpoints with exact resume, configs, plots
and the training-throughput benchmark."""
