"""Analysis tools built on the tabulated twin: batch runs, measured data, identification,
inverse planning and uncertainty bands.

Each module stands on :mod:`twin`'s core (mechanism, dynamics, tabulated model) and nothing
in the core imports from here.
"""

__all__ = ["batch", "identify", "inverse", "measured", "uncertainty"]
