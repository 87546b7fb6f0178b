"""lfd-deburr: learning-from-demonstration trajectory compensation for robotic deburring.

Units everywhere (wire, files, library): length mm, angle deg, force N, torque N·m, time s.
Frames and signs: see docs/design.md §3 (y feed, z outward normal, x across the cut).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
