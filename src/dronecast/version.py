"""The package version, written once: pyproject.toml reads it (dynamic version), ``dronecast
--version`` prints it. Imports nothing."""

__version__ = "0.1.0"
