"""The simulator: synthetic RGB-D recordings with ground truth and a realistic sensor model."""
