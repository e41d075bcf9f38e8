"""Microscope backends behind one protocol (``base``); the simulator lives in :mod:`atomlib.sim`."""

from atomlib.drivers.base import GroundTruth, Manipulation, Microscope, SafetyError, SafetyLimits, Scan, ScanRegion

__all__ = ["GroundTruth", "Manipulation", "Microscope", "SafetyError", "SafetyLimits", "Scan", "ScanRegion"]
