"""An example third-party roadstream plugin package (see plugins/README.md)."""
