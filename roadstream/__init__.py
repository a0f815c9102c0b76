"""roadstream: road elevation, ISO 8608 class and IRI from suspension accelerations, streamed."""

__version__ = "0.1.0"
