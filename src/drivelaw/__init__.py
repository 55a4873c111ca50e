"""drivelaw: a Lightning experiment platform for the DriveLaW driving world model."""

__version__ = "0.1.0"
