"""Synchronisation, force transforms, and the HDF5 experiment writer and reader."""

from recorder.reader import Experiment, open_experiment

__all__ = ["Experiment", "open_experiment"]
