"""The exit codes of every ``roadstream`` command (the README and docs/inputs.md promise them).

0 success; 1 a failure of the run itself (an internal error, a stage that stopped the graph, an output
that could not be finished); 2 bad input (unknown scenario, malformed file, invalid graph or option).
"""

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILURE", "EXIT_OK"]
