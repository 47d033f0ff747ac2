"""The library version (one place, read by the package, caches and manifests)."""

__version__ = "0.1.0"
