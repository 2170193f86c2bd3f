"""qacitsd: QACITS pointing control for vortex coronagraphs (daemon, estimator, controller)."""

__version__ = "0.1.0"
