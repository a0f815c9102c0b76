"""tools/population: a vehicle's later drive (another plan, the same car, started from the stored car)."""

from __future__ import annotations

from pathlib import Path

import yaml

from tools.population.cars import check_evaluation_seed
from tools.population.chain import CAUSAL_GRAPH, graph_variant
from tools.population.harness import later_plan_seed


def test_later_plan_seed_stays_in_its_thousand_and_differs() -> None:
    for s in (900000, 900499, 900500, 900999, 770123):
        t = later_plan_seed(s)
        assert t != s and t // 1000 == s // 1000 and later_plan_seed(t) == s
        check_evaluation_seed(t)


def test_graph_variant_adds_the_store_and_start_from(tmp_path: Path) -> None:
    stored = tmp_path / "car.yaml"
    g = yaml.safe_load(graph_variant(CAUSAL_GRAPH, tmp_path / "g.yaml", start_from=stored, store=stored).read_text())
    assert g["vehicle"]["start_from"] == str(stored.resolve())
    assert Path(g["vehicle"]["params"]).is_absolute() and Path(g["vehicle"]["params"]).is_file()
    st = g["stages"][-1]
    assert st["plugin"] == "vehicle_store" and st["params"]["path"] == str(stored.resolve())
    from roadstream.core.graph import compile_graph, load_graph

    compile_graph(load_graph(tmp_path / "g.yaml"))  # a valid graph: the store hangs off the pasckf stage
