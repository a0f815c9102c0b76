"""The stream-graph core: batches, stages, the plugin registry, graph files, the runtime, hot swap.

Modules (import from them directly; this package imports nothing eagerly):

* :mod:`.batch`    -- the columnar ``Batch`` (int64 ns times + named float columns)
* :mod:`.stage`    -- the ``Stage`` base class, ``StageContext``, ``StageSnapshot``
* :mod:`.params`   -- typed ``Params`` dataclasses built from YAML
* :mod:`.registry` -- plugin names -> classes (built-ins, entry points, local files)
* :mod:`.graph`    -- graph files: schema, validation, drawing
* :mod:`.clock`    -- ``RealtimeClock`` and ``FastClock``
* :mod:`.runtime`  -- the scheduler, bounded queues, shutdown, status
* :mod:`.swap`     -- what a hot swap changes (``diff_plans``) and its ``SwapResult``; the runtime applies it
  (``Runtime.apply_swap``); the watcher and the Zenoh control queryable are :mod:`roadstream.control`
* :mod:`.commands` -- the CLI's ``cmd_run``, ``cmd_graph``, ``cmd_plugins``, ``cmd_replay``
* :mod:`.errors`   -- ``RoadstreamError`` and its tree
"""
