"""Image data: the training images, synthetic pairs with known homographies, posed plane scenes."""
