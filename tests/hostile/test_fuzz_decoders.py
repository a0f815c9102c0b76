"""Property tests of every input decoder (issue 13, item 2), on the targets of tools/fuzz.py.

MCAP records (random bytes, mutated valid files, the compiled record walk, chunk bodies, the bulk JSON
join), CAN frames and log lines (candump, ASC, TRC, python-can CSV, BLF), CSV rows: no exception other
than the documented ones, every channel's times strictly increasing within 0..2**63-1 ns, each example
under a time limit (a hang fails it), the address space capped (a bomb is a MemoryError). Derandomized,
so a run is repeatable; ``tools/fuzz.py --seconds N`` runs the same targets at random for longer.
"""

from __future__ import annotations

import logging

import pytest

from tools.fuzz import TARGETS, memory_cap, run_target, warm_up

EXAMPLES = {"can_text": 80, "can_blf": 100, "csv_mutated": 100, "mcap_mutated": 150}


@pytest.fixture(scope="module", autouse=True)
def _warm_and_quiet() -> None:
    warm_up()
    levels = {n: logging.getLogger(n).level for n in ("roadstream", "can")}
    for n in levels:
        logging.getLogger(n).setLevel(logging.CRITICAL)
    yield
    for n, lv in levels.items():
        logging.getLogger(n).setLevel(lv)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_fuzz_decoder(name: str) -> None:
    with memory_cap(1 << 30):
        n = run_target(TARGETS[name], examples=EXAMPLES.get(name, 300), example_timeout=20.0)
    assert n > 0
