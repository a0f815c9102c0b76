from core_helpers import graph_file  # noqa: F401  (fixture)
