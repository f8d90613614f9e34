"""Training the learned frontend: clips with ground truth, augmentation, induced flow targets, the loop."""
