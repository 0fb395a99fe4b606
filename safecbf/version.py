"""The package's version, read by the package's face, result files and the course's sdist."""

__version__ = "0.1.0"
