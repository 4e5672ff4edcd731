"""FPID-APFM companion: a MAVLink offboard companion that flies the FPID-APFM planner."""

__version__ = "0.1.0"
__all__ = ["__version__"]
