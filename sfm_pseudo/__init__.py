"""sfm-pseudo: metric sparse pseudo depths for calibrated surround camera rigs."""

__version__ = "0.1.0"
