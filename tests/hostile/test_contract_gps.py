"""A GPS row without a fix is left out of /vehicle/gps (foxglove.LocationFix has no null latitude)."""

from __future__ import annotations

import json

import numpy as np

from roadstream.core.batch import Batch
from roadstream.io.contract import encode


def test_gps_rows_without_a_fix_are_left_out() -> None:
    b = Batch(np.array([0, 100_000_000, 200_000_000], dtype=np.int64),
              {"latitude": np.array([48.1, np.nan, 48.2]), "longitude": np.array([11.5, 11.6, 11.7]),
               "altitude": np.array([500.0, 501.0, np.nan])})
    msgs = list(encode("gps", b))
    assert [t for _topic, t, _p in msgs] == [0, 200_000_000]
    last = json.loads(msgs[-1][2])
    assert last["latitude"] == 48.2 and last["altitude"] == 0.0
