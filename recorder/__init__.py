"""Synchronisation, force transforms, and the HDF5 experiment writer and reader."""
