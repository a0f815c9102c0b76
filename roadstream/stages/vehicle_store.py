"""vehicle_store sink: keep the car identified online as a vehicle file, for the next drive to start on.

The pasckf stage carries the car in use on every row (its ``id_*`` columns: the force law per unit sprung
mass, kt/mu and ms/mu) and flags the row where an identified car was taken into use (``id_event``). This
sink turns the latest such car into a vehicle file (the unsprung mass, the scale the identification holds,
from the graph's vehicle file) and replaces ``path`` atomically each time the car changes, so a crash never
leaves half a file. A graph whose ``vehicle.start_from`` names the same file starts its next run on that
car: the first ``identify_s`` of a drive then no longer runs on the generic vehicle file.

Measured on development cars 600000-600015 (tools/iri_study.py ``analyse --variant carfile --before-s 33``
against ``--variant shipped``: the shipped causal
chain started from a car identified on the same car's data after 40 s, disjoint from the first 33 s
scored): IRI per 100 m error in the first 33 s, median 7.6 % -> 2.3 %, 95th percentile 56.8 % -> 7.8 %;
whole drives 3.7 % -> 2.1 % and 36.9 % -> 8.6 %.

A damper identified as a curve (``id_curve`` 1) is stored as its parametric stand-in (the columns carry
no curve); the next drive re-identifies it after ``identify_s`` as usual.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage, StageError
from roadstream.physics.vehicle import VehicleParams

#: the pasckf stage's id_* columns -> the force-law term they hold (per unit sprung mass)
LAW_COLUMNS = (("ks_l", "id_ks_l_ms"), ("ks_n", "id_ks_n_ms"), ("cs_l", "id_cs_l_ms"), ("cs_a", "id_cs_a_ms"),
               ("cs_n", "id_cs_n_ms"))
NEEDED = ("id_event", "id_ms_mu", "id_kt_mu") + tuple(c for _k, c in LAW_COLUMNS)


@dataclass(frozen=True)
class VehicleStoreParams:
    path: str = field(default="out/vehicle_identified.yaml", metadata={
        "doc": "the vehicle file to keep (relative to the graph file); replaced atomically at each identified "
               "car; name it in the graph's vehicle.start_from to start the next run on it"})


def car_from_row(nominal: VehicleParams, row: Mapping[str, float]) -> VehicleParams:
    """The car of one row's ``id_*`` values: ms = (ms/mu) mu, each force-law term (per unit ms) times ms,
    kt = (kt/mu) mu, with mu (and the curves' absence) from ``nominal``. kt/mu is the one the filters use
    (``id_kt_mu_used``: the fit's, or the vehicle file's where the fit was not significant) when the row
    has it, else the fit's (``id_kt_mu``)."""
    ms = row["id_ms_mu"] * nominal.mu
    law = {k: row[c] * ms for k, c in LAW_COLUMNS}
    kt_mu = row.get("id_kt_mu_used", row["id_kt_mu"])
    return VehicleParams(ms=ms, mu=nominal.mu, kt=kt_mu * nominal.mu, **law)


class VehicleStore(Stage):
    """Writes the latest car the pasckf stage took into use to ``path`` (see the module docstring)."""

    Params = VehicleStoreParams
    inputs = {"in": "road_estimate"}
    outputs: Mapping[str, str] = {}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        n = 4
        t = np.arange(n, dtype=np.int64) * 10_000_000
        v = VehicleParams()
        cols: dict[str, np.ndarray] = {"id_event": np.array([0.0, 1.0, 0.0, 0.0]),
                                       "id_ms_mu": np.full(n, v.ms / v.mu), "id_kt_mu": np.full(n, v.kt / v.mu)}
        for k, c in LAW_COLUMNS:
            cols[c] = np.full(n, getattr(v, k) / v.ms)
        return {"in": Batch(t, cols)}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"path": "vehicle_identified.yaml"}

    def _init(self, state: Any) -> None:
        self.stored: dict[str, float] | None = None if state is None else dict(state)
        self.nominal: VehicleParams | None = None
        self.writes = 0

    def _target(self) -> Path:
        p = Path(self.params.path).expanduser()
        return p if p.is_absolute() else self.context.base_dir / p

    def _process_batch(self, batch: Batch) -> None:
        if "id_event" not in batch or not np.any(batch["id_event"] > 0):
            return None
        missing = [c for c in NEEDED if c not in batch]
        if missing:
            raise StageError(f"stage {self.stage_id!r}: input has id_event but lacks {missing} (connect it to a "
                             "pasckf stage that identifies)", self.stage_id)
        i = int(np.flatnonzero(batch["id_event"] > 0)[-1])
        row = {c: float(batch[c][i]) for c in NEEDED + ("id_kt_mu_used",) if c in batch}
        if not all(math.isfinite(v) for v in row.values()) or not (row["id_ms_mu"] > 0 and row["id_kt_mu"] > 0):
            self.log.warning("stage %r: identified car at row %d has non-finite or non-positive values %s: not "
                             "stored", self.stage_id, i, row)
            return None
        if self.nominal is None:
            self.nominal = self.context.vehicle_params()
        try:
            car = car_from_row(self.nominal, row)
        except ValueError as exc:  # VehicleParamsError: outside the vehicle file's ranges
            self.log.warning("stage %r: identified car at row %d is not a valid vehicle (%s): not stored",
                             self.stage_id, i, exc)
            return None
        self._write(car)
        self.stored = row
        return None

    def _write(self, car: VehicleParams) -> None:
        import yaml

        target = self._target()
        target.parent.mkdir(parents=True, exist_ok=True)
        text = ("# written by roadstream's vehicle_store sink: the car identified online (per unit masses, mu "
                "from the graph's vehicle file)\n" + yaml.safe_dump(car.to_dict(), sort_keys=False))
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.writes += 1
        self.log.info("stage %r: stored the identified car in %s", self.stage_id, target)

    def _snapshot(self) -> tuple[tuple[str, float], ...] | None:
        return None if self.stored is None else tuple(sorted(self.stored.items()))
