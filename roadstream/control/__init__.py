"""Ways to change a running graph from outside it: the file watcher and the Zenoh control queryable.

Both only call the runtime's public API (:meth:`~roadstream.core.runtime.Runtime.request_swap`,
``plan``, ``status``); the swap itself is :mod:`roadstream.core.swap` and
:meth:`Runtime.apply_swap <roadstream.core.runtime.Runtime.apply_swap>`.
"""
