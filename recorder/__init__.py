"""Synchronisation, force transforms, and the HDF5 experiment writer and reader."""

from recorder.reader import Experiment, ExperimentFileError, open_experiment

__all__ = ["Experiment", "ExperimentFileError", "open_experiment"]
