"""innovcnn: PVNet baseline and the Innovation CNN pose refiner, trained on datagen's data."""
__version__ = "0.1.0"
