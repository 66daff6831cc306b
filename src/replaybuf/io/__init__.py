"""Buffers in files: the HDF5 format (imported on first use, as it needs h5py)."""
