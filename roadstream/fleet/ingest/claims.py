"""``fleet-ingest``'s view of the other shards: the foreign vehicles it drops must be claimed by another process.

:class:`ShardClaims` is a part of :class:`~roadstream.fleet.ingest.service.FleetIngestService` (its
attributes are the service's: ``registry``, ``filter``, ``stats``, ``claim_grace_s``, ``max_vehicles``,
the ``_foreign_*`` tables that ``_route`` and ``on_frame`` fill); :mod:`.shard` holds the registry of
liveliness claims and the hash space.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from .shard import ShardRegistry, VehicleFilter

__all__ = ["ShardClaims"]

log = logging.getLogger("roadstream.fleet.ingest")


class ShardClaims:
    """Follows the foreign vehicles' claims, counts the unclaimed, and reports this shard's coverage."""

    registry: ShardRegistry | None
    filter: VehicleFilter
    stats: dict[str, int]
    claim_grace_s: float
    max_vehicles: int
    keys: list[str]
    out_name: str
    _foreign_tick: dict[str, None]
    _foreign_seen: dict[str, float]
    _foreign_pending: dict[str, float]
    _foreign_verified: set[str]
    _foreign_flagged: set[str]
    _next_claim_check: float
    _error: Callable[[str], None]  # the service's: count, keep and log an error

    def _check_claims(self, now: float) -> None:
        """Follow the foreign vehicles (frames dropped as another shard's): each must be claimed by another
        fleet-ingest within claim_grace_s, else it is counted ``unclaimed`` and logged: nobody estimates it.
        And take the registry's overlap counters (vehicles claimed by this and another process)."""
        reg, st, grace = self.registry, self.stats, self.claim_grace_s
        seen, pending = self._foreign_seen, self._foreign_pending
        cap = 4 * self.max_vehicles
        if self._foreign_tick:
            ft, self._foreign_tick = self._foreign_tick, {}  # (callback handler: Zenoh's threads add to it)
            for vid in list(ft):
                if vid not in seen and len(seen) >= cap:  # bounded: fake ids must not grow it
                    seen.clear()
                    pending.clear()
                seen[vid] = now
                if reg is None:
                    continue
                if reg.claimed_by_others(vid, now - grace):
                    pending.pop(vid, None)
                    self._foreign_flagged.discard(vid)
                    self._verified(vid)
                elif vid not in pending and vid not in self._foreign_flagged:
                    pending[vid] = now
        if now < self._next_claim_check:
            return
        self._next_claim_check = now + min(1.0, grace / 2)
        for vid in [v for v, t in seen.items() if t < now - grace]:
            del seen[vid]
        st["foreign_vehicles"] = len(seen)
        if reg is None:
            return
        flagged = []
        for vid, t in list(pending.items()):
            if now - t < grace:
                continue
            del pending[vid]
            if reg.claimed_by_others(vid, t):
                self._verified(vid)
            else:
                if len(self._foreign_flagged) >= cap:
                    self._foreign_flagged.clear()
                self._foreign_flagged.add(vid)
                flagged.append(vid)
        if flagged:
            st["unclaimed"] += len(flagged)
            self._error(f"{len(flagged)} vehicle(s) outside this shard ({self.filter.spec_chunk()}) "
                        f"estimated by no fleet-ingest for {grace:g} s (a shard missing, full or with "
                        "another N?): "
                        + ", ".join(repr(v) for v in flagged[:5]) + (" ..." if len(flagged) > 5 else ""))
        st["overlap"] = reg.stats["overlap"]
        st["overlap_now"] = reg.overlapping()
        st["instances"] = len(reg.instances())

    def _verified(self, vid: str) -> None:
        if vid not in self._foreign_verified:
            if len(self._foreign_verified) >= 4 * self.max_vehicles:
                self._foreign_verified.clear()
            self._foreign_verified.add(vid)
            self.stats["foreign_claimed"] += 1

    def shard_status(self) -> dict[str, Any]:
        """This process's part of the fleet and what it sees of the others (for the report and the CLI)."""
        out: dict[str, Any] = {"shard": str(self.filter.shard) if self.filter.shard else None,
                               "selectors": list(self.filter.selectors), "subscriptions": list(self.keys),
                               "spec": self.filter.spec_chunk()}
        if self.registry is not None:
            out.update(self.registry.coverage())
            out["zid"] = self.registry.zid
        return out

    def _coverage_changed(self) -> None:
        """Log the live instances and the hash space's coverage whenever an instance comes or goes."""
        if self.registry is None:
            return
        cov = self.registry.coverage()
        specs = ", ".join(cov["specs"])
        if cov["uncovered"] is None:
            log.warning("fleet-ingest: %d instance(s) on estimate/%s: %s (selectors: coverage not computed; "
                        "see the 'overlap' and 'unclaimed' counters)", cov["instances"], self.out_name, specs)
        elif cov["uncovered"] or cov["overlapped"]:
            log.error("fleet-ingest: %d instance(s) on estimate/%s: %s: %.1f %% of the vehicles in no shard, "
                      "%.1f %% in more than one", cov["instances"], self.out_name, specs,
                      100 * cov["uncovered"], 100 * cov["overlapped"])
        else:
            log.info("fleet-ingest: %d instance(s) on estimate/%s: %s: every vehicle in exactly one",
                     cov["instances"], self.out_name, specs)
