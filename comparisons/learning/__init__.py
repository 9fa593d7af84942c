"""The learning library: scenarios, data, predictors, losses, training, metrics, experiments."""
