"""Reading and writing gift's inputs and outputs: images, text lists, HDF5 files."""
