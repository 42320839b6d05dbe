"""Joint maps (calibration files) shipped with the arm service."""
