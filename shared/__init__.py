"""Code both sides import: wire formats, configuration, logging, time, geometry and the digital twin."""

__version__ = "0.1.0"
