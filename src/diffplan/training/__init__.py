"""Training the planner with Lightning: module, data, safetensors checkpoints, the ``train`` entry point."""
