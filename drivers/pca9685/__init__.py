"""pca9685 bus driver."""
