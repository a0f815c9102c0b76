"""Fleet ingest: one process estimates the road under many vehicles, one batched kernel call per tick.

The vehicle half of a split graph (config/split_vehicle.yaml) publishes its resampled 100 Hz
grid as link frames on ``roadstream/@v1/vehicle/<id>/link/<name>`` (port ``estimate``:
acc_sprung, acc_unsprung, speed, distance, latitude, longitude, gap). Instead of one cloud
graph per vehicle (config/split_cloud.yaml: narx -> pasckf -> arbiter), the
:class:`FleetIngestService` subscribes to ``roadstream/@v1/vehicle/*/link/<name>`` and runs
the same chain for ALL vehicles at once in a :class:`FleetEstimator`:

* **slots**: a vehicle gets a slot (lane) the first time it is seen; capacity grows by
  doubling; every state array has the slot axis (NARX delay lines, road-class ring buffer,
  input high-pass, SCKF, the fusion blend's filter, the stages' held rows).
* **ticks**: every ``tick_s`` (default 0.1 s) the frames that arrived are concatenated per
  vehicle and the vehicles with pending samples are the *active lanes*. Each kernel is called
  ONCE per tick over the active lanes, vehicles on the fast (last) axis: NARX
  (:func:`~roadstream.kernels.narx_batched.narx_run_batched`), the input high-pass and the
  fusion's blend filter (:mod:`roadstream.kernels.sos_batched`), the PASCKF
  (:func:`~roadstream.kernels.sckf_batched.sckf_run_batched`, gq per vehicle per sample from
  the road class), the road-class bookkeeping and the fusion arbiter (numpy over (rows, lanes)).
  Only the road-class *fit* (a Welch PSD, once per vehicle per ``class_update_s``) runs as
  Python per vehicle: per fit, not per sample or frame. Each vehicle fits at its own phase
  (:func:`class_phase`), so vehicles that start together do not all fit in the same tick.
* **masking**: vehicles deliver different sample counts per tick. The tick's tables are
  padded to the largest count, ``counts[v]`` says how many rows lane v has. NARX and the
  high-passes skip padded rows (the lane's state does not move). The SCKF kernel has no
  per-lane count, so padding rows get t = the lane's last time (0 predict steps) and z = NaN
  (an invalid sample: the update is skipped and (x, S) kept); the only side effect, the
  samples-since-init counter, is corrected after the call, so a padded lane equals an unpadded
  run to the bit. Lanes with no rows for a kernel are left out of its call.
* **row alignment** as the stages do it (roadstream/stages/_delay.py): the NARX answers one sample late,
  the PASCKF pairs sample k + 1 with the state at k, so the estimate of row q leaves when row
  q + 2 has arrived. At a vehicle's end frame the held rows are flushed with NaN estimates,
  as the stages' flush does, so every input row comes out exactly once.

Its parameters are the stages' own Params classes (``FleetParams.narx``, ``.pasckf``, ``.arbiter``), and
the alignment, input high-pass, road-class fit and hysteresis, eta and the arbiter's rules (fusion and
paper mode) are the same lane-first kernels the stages call (roadstream/kernels/align.py, input_hp.py,
road_class.py, arbiter_rules.py; tests/kernels/test_chain_lanes.py: lanes == a loop over single lanes).
The result equals the single-vehicle chain narx (``estimator: narx``, ``class_phase`` = the vehicle's) ->
pasckf -> arbiter per vehicle (tests/fleet/test_ingest.py). Not yet over lanes: online vehicle
identification (``identify_s`` must be 0: the lane-batched SCKF takes one car for all lanes) and the
Eq. 5 inverse; FleetParams refuses them by name.

**Estimate frames** (:func:`~roadstream.io.zenoh_codec.encode_frame`, one per vehicle per tick
with rows, port ``estimate``, ``seq`` 0, 1, ... per vehicle, an end frame after the vehicle's
end frame) on ``roadstream/@v1/vehicle/<id>/estimate/fleet``; columns (``ESTIMATE_COLUMNS``,
float64, t_ns int64 = the input row's time):

    elevation          the fused road elevation zr (m; NaN where there is none)
    sigma              its sigma (m)
    source             0 narx, 1 pasckf, 2 fused, 3 none (the /estimate/road contract)
    source_reason      the arbiter's code (SOURCE_NAMES of roadstream.kernels.arbiter)
    weight             the PASCKF's share of the blend
    road_class         the NARX's class (0 = A ... 7 = H)
    narx_elevation, narx_sigma, narx_gq      the NARX estimate, its sigma, the class Gd(n0) (m^3)
    pasckf_elevation, pasckf_sigma           the PASCKF zr and its posterior sigma (m)
    eta, converged, gamma, stroke_rate       Eq. 28, the NIS detector, the Q scale, zs' - zu' (m/s)
    speed, distance, latitude, longitude     the input row's (NaN where the frame had none)

**The per-frame path** is kept small, so that 1000 vehicles at 100 Hz fit one core with Zenoh
(docs/FLEET_INGEST.md, tools/fleet_ingest_bench.py): Zenoh queues the samples in a FIFO
channel the tick thread drains; a frame's header is decoded with the layout cached per header
(:mod:`roadstream.io.frame_fast`, exactly decode_frame's result); the frames of vehicles that
share a layout are copied into the tick's (rows, lanes) input tables in one numpy operation per
column (:meth:`FleetEstimator.step_tables`); the estimate frames are written from the output
tables with a cached header (byte for byte encode_frame's) and sent with ``session.put``
(one declared publisher per vehicle makes Zenoh match every *incoming* sample against them).

Errors (a frame that does not decode, a missing port or column, a wrong shape or dtype,
time going backwards) are logged and kept in ``FleetIngestService.errors`` naming the
vehicle, the field and the value; that frame is dropped and the other vehicles go on.

**Hostile input** (every rejection counted in ``FleetIngestService.stats``): whatever a frame's
bytes, decoding fails with a FrameError for that frame only (``bad_frames``); at most
``max_vehicles`` streams are open, a new vehicle beyond them is refused (``refused``), a
vehicle without a frame for ``idle_timeout_s`` (10 s while all slots are taken) is ended and
its slot freed (``evicted``; the state shrinks when at most a quarter is used), a vehicle whose
stream ended gives its slot back too; a frame must fit the vehicle's stream: the same stream id
(the optional ``stream`` of the link frame header) and a seq from 64 below to ``max_seq_jump``
above the next expected, else it is rejected (``seq_rejected``) or, an end frame, ignored
(``eos_ignored``); ``resync_frames`` consecutive frames of one other stream are a restarted
sender (``new_streams``: the old stream ends, the new one starts from a fresh state); a frame over
``max_frame_rows`` rows is dropped (``oversize``), and a vehicle's frames beyond ``max_tick_rows``
rows in a tick wait for the next ticks (the tick's tables are rows x vehicles: one fast sender
must not blow them up), up to 8 x ``max_tick_rows`` waiting (beyond: dropped, ``oversize``).
``roadstream fleet-ingest`` stops cleanly on SIGTERM as on Ctrl-C.

Several processes or machines split a fleet with ``--shard I/N`` (a stable BLAKE2b hash of the vehicle
id) or ``--vehicles KEYEXPR`` (:mod:`.shard`; docs/FLEET_INGEST.md, "Sharding"); liveliness claims make an
overlap or an uncovered vehicle visible in the stats.
"""

from .cli import add_ingest_command, cmd_fleet_ingest
from .estimator import ESTIMATE_COLUMNS, FleetEstimator, FleetOutput, FleetParams, IngestError, estimate_key
from .service import FleetIngestService
from .shard import ShardSpec, shard_of

__all__ = [
    "ESTIMATE_COLUMNS",
    "FleetEstimator",
    "FleetIngestService",
    "FleetOutput",
    "FleetParams",
    "IngestError",
    "ShardSpec",
    "add_ingest_command",
    "cmd_fleet_ingest",
    "estimate_key",
    "shard_of",
]
