"""datagen: headless synthetic training data for 6D pose estimation, in the BOP format."""
__version__ = "0.1.0"
