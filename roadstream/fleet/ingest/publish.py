"""``fleet-ingest``'s way out: the estimates of a tick as link frames on ``estimate/<out_name>`` keys.

:class:`EstimatePublishing` is a part of :class:`~roadstream.fleet.ingest.service.FleetIngestService`
(its attributes are the service's: ``session``, ``publish``, ``out_name``, ``stats``, the per-vehicle
sequence numbers ``_out_seq``, the cached publishers ``_pubs``, the cached ``_encoder``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .estimator import ESTIMATE_COLUMNS, FleetOutput, estimate_key

__all__ = ["EstimatePublishing"]


class EstimatePublishing:
    """Encodes a tick's output per vehicle (the cached estimate header where the columns allow) and puts it."""

    session: Any
    publish: str
    out_name: str
    stats: dict[str, int]
    _declared: list[Any]
    _encoder: Any
    _end_reason: dict[str, str]
    _out_seq: dict[str, int]
    _pubs: dict[str, Any]

    def _publisher(self, vid: str) -> Any:
        """The callable that publishes one estimate frame of ``vid``.

        ``publish="session"`` (default): ``session.put`` on the vehicle's key (a cached KeyExpr).
        Declaring one Zenoh publisher per vehicle (``publish="publisher"``) costs the session's
        receive thread ~100 us per *incoming* frame at 1000 vehicles (Zenoh matches every
        incoming sample against the declared publishers), so the session put is the default.
        """
        pub = self._pubs.get(vid)
        if pub is None:
            import zenoh

            from roadstream.io.zenoh_codec import FRAME_SCHEMA

            enc = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(FRAME_SCHEMA)
            if self.publish == "publisher":
                p = self.session.declare_publisher(
                    estimate_key(vid, self.out_name), encoding=enc,
                    congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
                self._declared.append(p)
                pub = p.put
            else:
                put, ke, cc = self.session.put, zenoh.KeyExpr(estimate_key(vid, self.out_name)), \
                    zenoh.CongestionControl.BLOCK

                def pub(payload: bytes, put: Any = put, ke: Any = ke, enc: Any = enc, cc: Any = cc) -> None:
                    put(ke, payload, encoding=enc, congestion_control=cc)
            self._pubs[vid] = pub
        return pub

    def _publish(self, out: FleetOutput, ended: Sequence[str]) -> None:
        from roadstream.io.zenoh_codec import encode_frame

        cnt = out.counts
        lanes = np.flatnonzero(cnt > 0)
        fast = out.t_ns.dtype == np.int64 and all(out.cols[k].dtype == np.float64 for k in ESTIMATE_COLUMNS)
        osq = self._out_seq
        for n in np.unique(cnt[lanes]).tolist():
            sel = lanes[cnt[lanes] == n]
            vids = [out.vehicles[i] for i in sel.tolist()]
            seqs = [osq.get(v, 0) for v in vids]
            if fast:
                frames = self._encoder.frames(seqs, sel, n, out.t_ns, out.cols)
            else:
                frames = [encode_frame(s, {"estimate": out.batch(i)})
                          for s, i in zip(seqs, sel.tolist(), strict=True)]
            for vid, seq, f in zip(vids, seqs, frames, strict=True):
                self._publisher(vid)(f)
                osq[vid] = seq + 1
            self.stats["frames_out"] += len(vids)
            self.stats["samples_out"] += n * len(vids)
        for vid in ended:
            seq = osq.get(vid, 0)
            reason = self._end_reason.get(vid, "end_of_stream")
            self._publisher(vid)(encode_frame(seq, {}, eos=True, reason=reason))
            osq[vid] = seq + 1
