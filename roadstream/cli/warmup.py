"""``roadstream warmup [GRAPH ...]``: compile every numba kernel the graphs use into numba's disk cache.

A first ``roadstream run`` with an empty cache spends most of its start-up compiling (issue 14 item 5,
docs/BENCHMARKS.md); run this once after installing (or in an image build) and the first run loads
cached code instead. The cache goes where numba puts it for the process that runs this command:
``NUMBA_CACHE_DIR`` when set (set it the same way for the runs that should find it), else the
``__pycache__`` beside each kernel's source when writable, else numba's per-user cache directory.

What is warmed: every compiled kernel of roadstream on tiny inputs (the simulator, the SCKF plain and
traced, the batched SCKF, NARX, the filters, the MCAP codec, IRI), then each graph's operators through
their own ``Stage.warm_up`` (the runtime's warm-up at open, which loads what the first batch would).
Opening a graph's sources and sinks is not needed and is not done (no Zenoh session, no file written).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import IO, Any, Callable, Iterable

import numpy as np

log = logging.getLogger("roadstream.warmup")


def _simulator() -> None:
    from roadstream.physics.road import generate_route
    from roadstream.physics.simulate import integrate
    from roadstream.physics.vehicle import VehicleParams

    integrate(VehicleParams(), generate_route("C:20", seed=1, lead_in_m=5.0), speeds=(10.0,), segment_ends=(20.0,),
              duration_s=0.01)


def _filters() -> None:
    from roadstream.kernels.sckf import SckfParams, sckf_init
    from roadstream.kernels.sckf_batched import batch_init, sckf_run_batched
    from roadstream.kernels.sckf_numba import sckf_run, sckf_run_traced

    p = SckfParams()
    t = np.arange(4, dtype=np.int64) * 10_000_000
    z = np.zeros((4, 2))
    sckf_run(sckf_init(p), t, z, 10.0, p)
    sckf_run_traced(sckf_init(p), t, z, 10.0, p)
    sckf_run_batched(batch_init(p, 2), np.repeat(t[:, None], 2, 1), np.zeros((4, 2, 2)), 10.0, p)


def _narx() -> None:
    from roadstream.kernels.narx import load_model, narx_init_state, narx_run
    from roadstream.kernels.narx_batched import narx_batch_init, narx_run_batched

    m = load_model()
    narx_run(m, narx_init_state(m), np.zeros(4), np.zeros(4))
    narx_run_batched(m, narx_batch_init(m, 2), np.zeros((4, 2)), np.zeros((4, 2)))


def _sos() -> None:
    from roadstream.kernels.elevation import elevation_init, integrated_elevation
    from roadstream.kernels.sos import sosfilt_fast
    from roadstream.kernels.sos_batched import sos_run_lanes

    sos = np.array([[0.9, -1.8, 0.9, 1.0, -1.8, 0.81]])
    sosfilt_fast(sos, np.zeros(4), np.zeros((1, 2)))
    sos_run_lanes(sos, np.zeros((2, 1, 2)), np.zeros((4, 2)), np.array([4, 4], np.int64))
    integrated_elevation(elevation_init(), np.arange(4, dtype=np.int64) * 10_000_000, np.zeros((4, 7)),
                         np.zeros(4, bool))


def _codec() -> None:
    from roadstream.io import mcap_fast

    mcap_fast.warm_up()


def _iri() -> None:
    from roadstream.analysis.iri import iri_segments

    x = np.arange(0.0, 30.0, 0.25)
    iri_segments(x, np.zeros_like(x), segment_length=10.0)


KERNELS: dict[str, Callable[[], None]] = {"simulator": _simulator, "filters": _filters, "narx": _narx,
                                          "sos": _sos, "codec": _codec, "iri": _iri}


def _plan(path: Path) -> tuple[Any, Any]:
    """The graph's spec and compiled plan (a bad graph raises here, before any compiling)."""
    from roadstream.core.graph import compile_graph, load_graph
    from roadstream.resources import packaged_graph

    spec = load_graph(packaged_graph(path) or path)
    return spec, compile_graph(spec)


def _graph_operators(spec: Any, plan: Any) -> int:
    """Each operator of the graph through its own warm_up (its params, the runtime's warm-up input)."""
    from roadstream.core.stage import StageContext

    n = 0
    for sid in plan.order:
        sp = plan.stages[sid]
        if not (sp.cls.inputs and sp.cls.outputs):
            continue  # sources and sinks: their codecs are in KERNELS
        ctx = StageContext(stage_id=sid, plugin=sp.spec.plugin, vehicle_id=spec.vehicle_id,
                           vehicle_params_path=spec.vehicle_params, base_dir=spec.base_dir)
        sp.cls(sp.params, context=ctx).warm_up()
        n += 1
    return n


def warmup(graphs: Iterable[str | Path] = ("live",), out: IO[str] | None = None) -> int:
    """Compile (or load) every kernel, then the graphs' operators; prints one line per step. Returns 0."""
    import sys

    out = out or sys.stdout
    t_all = time.perf_counter()
    plans = [(g, *_plan(Path(g))) for g in graphs]  # every graph checked first: a bad one costs no compiling
    for name, fn in KERNELS.items():
        t0 = time.perf_counter()
        fn()
        print(f"warmup: {name:<10} {time.perf_counter() - t0:6.2f} s", file=out)
    for g, spec, plan in plans:
        t0 = time.perf_counter()
        n = _graph_operators(spec, plan)
        print(f"warmup: graph {g}: {n} operators {time.perf_counter() - t0:6.2f} s", file=out)
    from numba.core.config import CACHE_DIR

    where = CACHE_DIR or "the __pycache__ beside each kernel (or numba's user cache where not writable)"
    print(f"warmup: done in {time.perf_counter() - t_all:.2f} s; cache: {where}", file=out)
    return 0
