"""VertiAKD: cross-vehicle kinodynamic adaptation on vertically challenging terrain.

The learning core. Contracts live in one module each: :mod:`vertiakd.config` (presets, state and
vehicle configuration), :mod:`vertiakd.frames` (gravity-aligned body frame), :mod:`vertiakd.patches`
(terrain maps and patches), :mod:`vertiakd.logs` (the log format).
"""

from vertiakd.config import VehicleConfig, preset

__version__ = "0.1.0"
__all__ = ["VehicleConfig", "__version__", "preset"]
