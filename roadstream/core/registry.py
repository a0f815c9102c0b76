"""Find stage classes by name, python-can style.

Three kinds of plugin names, tried in this order:

1. a built-in name from ``plugins.BUILTIN_PLUGINS`` (``"narx"`` -> ``"plugins.narx:Narx"``),
   imported on first use;
2. an entry point in the group ``roadstream.plugins`` (third-party packages)::

       [project.entry-points."roadstream.plugins"]
       my_filter = "my_pkg.stages:MyFilter"

3. a spec: a local file ``path/to/file.py:Class`` (relative to the graph's folder; the file
   is re-imported when its mtime changes, for hot swap) or a module ``pkg.mod:Class``.

>>> resolve("passthrough").__name__
'Passthrough'
>>> resolve("nope")
Traceback (most recent call last):
...
roadstream.core.errors.PluginError: unknown plugin 'nope'; ...
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from .errors import PluginError
from .stage import Stage

__all__ = ["ENTRY_POINT_GROUP", "PluginInfo", "resolve", "list_plugins", "local_file_of", "builtin_plugins"]

ENTRY_POINT_GROUP = "roadstream.plugins"

_local_cache: dict[Path, tuple[tuple[int, int], Any]] = {}


def builtin_plugins() -> dict[str, str]:
    from plugins import BUILTIN_PLUGINS

    return dict(BUILTIN_PLUGINS)


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def local_file_of(name: str, base_dir: Path | None = None) -> Path | None:
    """The file of a ``path/to/file.py:Class`` plugin name (resolved), else None."""
    if ":" not in name:
        return None
    path, _, _ = name.rpartition(":")
    if not path.endswith(".py"):
        return None
    p = Path(path).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return p.resolve()


def _check_class(obj: Any, name: str) -> type[Stage]:
    if not (isinstance(obj, type) and issubclass(obj, Stage)):
        raise PluginError(f"plugin {name!r}: {obj!r} is not a Stage subclass")
    return obj


def _import_target(target: str, name: str) -> type[Stage]:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        raise PluginError(f"plugin {name!r}: module {module_name!r} failed to import: "
                          f"{type(exc).__name__}: {exc}") from None
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise PluginError(f"plugin {name!r}: module {module_name!r} has no class {attr!r}") from None
    return _check_class(obj, name)


def _load_local(path: Path, attr: str, name: str) -> type[Stage]:
    try:
        st = path.stat()
    except OSError:
        raise PluginError(f"plugin {name!r}: local plugin file {str(path)!r} does not exist") from None
    stamp = (st.st_mtime_ns, st.st_size)
    cached = _local_cache.get(path)
    if cached is not None and cached[0] == stamp:
        module = cached[1]
    else:
        # a fresh module name per version, so a reloaded file never mutates the running class
        digest = hashlib.sha1(f"{path}:{stamp}".encode()).hexdigest()[:12]
        mod_name = f"roadstream_local_{path.stem}_{digest}"
        spec = importlib.util.spec_from_file_location(mod_name, path)
        if spec is None or spec.loader is None:
            raise PluginError(f"plugin {name!r}: cannot import {str(path)!r}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:
            sys.modules.pop(mod_name, None)
            raise PluginError(f"plugin {name!r}: local file {str(path)!r} failed to import: "
                              f"{type(exc).__name__}: {exc}") from None
        _local_cache[path] = (stamp, module)
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise PluginError(f"plugin {name!r}: {str(path)!r} has no class {attr!r}") from None
    return _check_class(obj, name)


def resolve(name: str, base_dir: Path | None = None) -> type[Stage]:
    """The Stage class for a plugin name (built-in, entry point, file or module spec)."""
    builtins = builtin_plugins()
    if name in builtins:
        return _import_target(builtins[name], name)
    eps = _entry_points()
    if name in eps:
        try:
            obj = eps[name].load()
        except Exception as exc:
            raise PluginError(f"plugin {name!r}: entry point {eps[name].value!r} failed to load: "
                              f"{type(exc).__name__}: {exc}") from None
        return _check_class(obj, name)
    local = local_file_of(name, base_dir)
    if local is not None:
        return _load_local(local, name.rpartition(":")[2], name)
    if ":" in name:
        return _import_target(name, name)
    known = sorted(set(builtins) | set(eps))
    raise PluginError(f"unknown plugin {name!r}; known: {known} (or 'path/to/file.py:Class', 'module:Class')")


@dataclass(frozen=True)
class PluginInfo:
    """One row of ``roadstream plugins``: ``cls`` is None and ``error`` says why when it does not import."""

    name: str
    target: str
    origin: str  # "builtin" or "entry point"
    cls: type[Stage] | None
    error: str | None = None


def list_plugins() -> list[PluginInfo]:
    """Every built-in and entry-point plugin, importing each (failures are reported, not raised)."""
    rows: list[PluginInfo] = []
    builtins = builtin_plugins()
    for name, target in builtins.items():
        try:
            rows.append(PluginInfo(name, target, "builtin", _import_target(target, name)))
        except PluginError as exc:
            rows.append(PluginInfo(name, target, "builtin", None, str(exc)))
    for name, ep in _entry_points().items():
        if name in builtins:
            rows.append(PluginInfo(name, ep.value, "entry point", None,
                                   f"shadowed by the built-in plugin {name!r}"))
            continue
        try:
            rows.append(PluginInfo(name, ep.value, "entry point", _check_class(ep.load(), name)))
        except Exception as exc:
            rows.append(PluginInfo(name, ep.value, "entry point", None, f"{type(exc).__name__}: {exc}"))
    return rows
