"""ACT and Haptic-ACT: configuration, model, training data, training, inference."""
