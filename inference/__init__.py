"""Preprocessing, the paper's model zoo, datasets, training, evaluation and the streaming estimator."""
