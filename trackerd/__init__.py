"""trackerd: real-time multi-camera markerless human motion capture (PSO on GPU, after Rymut & Kwolek 2014)."""
__version__ = "0.1.0"
