"""Property tests of every input decoder (issue 13, item 2), on the targets of tools/fuzz.py.

MCAP records (random bytes, mutated valid files, the compiled record walk, chunk bodies, the bulk JSON
join), CAN frames and log lines (candump, ASC, TRC, python-can CSV, BLF), CSV rows, Zenoh link frames and
segment messages (any vehicle id, into the aggregator and the SQLite store), graph YAML: no exception other
than the documented ones, every channel's times strictly increasing within 0..2**63-1 ns, each example
under a time limit (a hang fails it), the address space capped (a bomb is a MemoryError). Derandomized,
so a run is repeatable; ``tools/fuzz.py --seconds N`` runs the same targets at random for longer.
"""

from __future__ import annotations

import logging

import pytest

from tools.fuzz import TARGETS, memory_cap, run_target, warm_up

EXAMPLES = {"can_text": 80, "can_blf": 100, "csv_mutated": 100, "mcap_mutated": 150, "graph_yaml": 150,
            "zenoh_segments": 200}


@pytest.fixture(scope="module", autouse=True)
def _warm_and_quiet() -> None:
    warm_up()
    levels = {n: logging.getLogger(n).level for n in ("roadstream", "can")}
    for n in levels:
        logging.getLogger(n).setLevel(logging.CRITICAL)
    yield
    for n, lv in levels.items():
        logging.getLogger(n).setLevel(lv)


def _load_yaml_leaks_reader_errors() -> bool:
    """roadstream.core.graph.load_yaml built its loader outside its try: a control character in the text raised
    yaml's ReaderError (exit 1, "internal failure") instead of GraphError. The fix is a patch to graph.py
    (/tmp/hostile_patches/graph_load_yaml_reader_error.diff); until it is in, graph_yaml is an expected failure."""
    from roadstream.core.errors import GraphError
    from roadstream.core.graph import load_yaml

    try:
        load_yaml("version: 1\x1f")
    except GraphError:
        return False
    except Exception:  # noqa: BLE001 - the bug
        return True
    return False


_PENDING = {"graph_yaml": _load_yaml_leaks_reader_errors()}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(
    strict=True, reason="load_yaml lets ReaderError out: graph.py patch pending")) if _PENDING.get(n) else n
    for n in sorted(TARGETS)])
def test_fuzz_decoder(name: str) -> None:
    with memory_cap(1 << 30):
        n = run_target(TARGETS[name], examples=EXAMPLES.get(name, 300), example_timeout=20.0)
    assert n > 0
