"""Find stage classes by name, python-can style.

Three kinds of plugin names, tried in this order:

1. a built-in name from ``roadstream.stages.BUILTIN_PLUGINS`` (``"narx"`` -> ``"roadstream.stages.narx:Narx"``),
   imported on first use;
2. an entry point in the group ``roadstream.plugins`` (third-party packages)::

       [project.entry-points."roadstream.plugins"]
       my_filter = "my_pkg.stages:MyFilter"

3. a spec: a local file ``path/to/file.py:Class`` (relative to the graph's folder; the file
   is re-imported when its mtime changes, for hot swap) or a module ``pkg.mod:Class``.

Specs (3) run code that neither roadstream nor an installed package vouches for, so they are
refused unless the caller's :class:`PluginPolicy` allows them (``roadstream run|graph|replay
--allow-local-plugins``; never over the Zenoh control queryable). :func:`check_name` decides
whether a name may load *without importing anything*; a local file is also parsed (not run)
to check that it defines the class, so a graph that will be rejected runs none of its code.

>>> resolve("passthrough").__name__
'Passthrough'
>>> resolve("nope")
Traceback (most recent call last):
...
roadstream.core.errors.PluginError: unknown plugin 'nope'; ...
>>> resolve("roadstream.testing.stages:Iir")
Traceback (most recent call last):
...
roadstream.core.errors.PluginError: plugin 'roadstream.testing.stages:Iir': 'module:Class' plugins are refused: ...
"""

from __future__ import annotations

import ast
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

__all__ = ["ENTRY_POINT_GROUP", "PluginInfo", "PluginPolicy", "TRUSTED", "resolve", "check_name", "plugin_kind",
           "list_plugins", "local_file_of", "builtin_plugins"]

ENTRY_POINT_GROUP = "roadstream.plugins"

MAX_LOCAL_PLUGIN_BYTES = 1 << 20
"""A local plugin file larger than this is refused (it is parsed before it is run)."""


@dataclass(frozen=True)
class PluginPolicy:
    """Which plugin names may load besides built-ins and ``roadstream.plugins`` entry points.

    The default allows neither local files (``path/file.py:Class``) nor arbitrary modules
    (``pkg.mod:Class``); ``--allow-local-plugins`` is :data:`TRUSTED` (both).
    """

    local_files: bool = False
    modules: bool = False


TRUSTED = PluginPolicy(local_files=True, modules=True)
_FLAG = "--allow-local-plugins"

_local_cache: dict[Path, tuple[tuple[int, int], Any]] = {}


def builtin_plugins() -> dict[str, str]:
    """The built-in stages (``roadstream.stages``), plus ``testing.*`` once :func:`roadstream.testing.enable` ran."""
    import roadstream.testing as testing
    from roadstream.stages import BUILTIN_PLUGINS

    table = dict(BUILTIN_PLUGINS)
    if testing.enabled():
        table.update(testing.TESTING_STAGES)
    return table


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


def plugin_kind(name: str, base_dir: Path | None = None) -> str:
    """``"builtin"``, ``"entry point"``, ``"local"``, ``"module"`` or ``"unknown"``; imports nothing."""
    if name in builtin_plugins():
        return "builtin"
    if name in _entry_points():
        return "entry point"
    if local_file_of(name, base_dir) is not None:
        return "local"
    return "module" if ":" in name else "unknown"


def _defines_class(path: Path, attr: str, name: str) -> None:
    """Parse (never run) a local plugin file: it must exist, be small and define ``class <attr>`` at top level."""
    try:
        st = path.stat()
        if not path.is_file():
            raise OSError
    except OSError:
        raise PluginError(f"plugin {name!r}: local plugin file {str(path)!r} does not exist") from None
    if st.st_size > MAX_LOCAL_PLUGIN_BYTES:
        raise PluginError(f"plugin {name!r}: local plugin file {str(path)!r} is larger than "
                          f"{MAX_LOCAL_PLUGIN_BYTES} bytes")
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (SyntaxError, ValueError) as exc:
        raise PluginError(f"plugin {name!r}: local file {str(path)!r} failed to import: SyntaxError: "
                          f"{getattr(exc, 'msg', exc)} (line {getattr(exc, 'lineno', '?')})") from None
    except OSError as exc:
        raise PluginError(f"plugin {name!r}: cannot read {str(path)!r}: {exc.strerror or exc}") from None
    names = {n.name for n in tree.body if isinstance(n, ast.ClassDef)}
    names |= {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
    names |= {(a.asname or a.name).split(".")[0] for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
              for a in n.names}
    if attr not in names:
        raise PluginError(f"plugin {name!r}: {str(path)!r} has no class {attr!r}")


def check_name(name: str, base_dir: Path | None = None, policy: PluginPolicy | None = None) -> str:
    """May ``name`` load under ``policy``? Returns its kind (see :func:`plugin_kind`); imports nothing.

    Raises :class:`PluginError` for an unknown name, a spec the policy refuses, a local file that
    is missing or does not define the class (found by parsing it, not running it).
    """
    policy = policy or PluginPolicy()
    kind = plugin_kind(name, base_dir)
    if kind == "local":
        if not policy.local_files:
            raise PluginError(f"plugin {name!r}: local-file plugins ('path/file.py:Class') are refused: they run "
                              f"the file's code; give {_FLAG} to trust this graph's files (docs/SECURITY.md)")
        path = local_file_of(name, base_dir)
        assert path is not None
        _defines_class(path, name.rpartition(":")[2], name)
    elif kind == "module":
        if not policy.modules:
            raise PluginError(f"plugin {name!r}: 'module:Class' plugins are refused: only built-in plugins and "
                              f"the {ENTRY_POINT_GROUP!r} entry points load by default; give {_FLAG} to import "
                              "any module (docs/SECURITY.md)")
        module_name, _, attr = name.partition(":")
        if not attr.isidentifier() or not all(p.isidentifier() for p in module_name.split(".")):
            raise PluginError(f"plugin {name!r}: expected 'pkg.module:Class'")
    elif kind == "unknown":
        known = sorted(set(builtin_plugins()) | set(_entry_points()))
        raise PluginError(f"unknown plugin {name!r}; known: {known} (or 'path/to/file.py:Class', 'module:Class' "
                          f"with {_FLAG})")
    return kind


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


def resolve(name: str, base_dir: Path | None = None, policy: PluginPolicy | None = None) -> type[Stage]:
    """The Stage class for a plugin name (built-in, entry point, or -- if ``policy`` allows -- a file or module
    spec)."""
    kind = check_name(name, base_dir, policy)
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
    if kind == "local" and local is not None:
        return _load_local(local, name.rpartition(":")[2], name)
    return _import_target(name, name)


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
            if ep.value != builtins[name]:  # the built-ins' own entry points (pyproject.toml) are the same rows
                rows.append(PluginInfo(name, ep.value, "entry point", None,
                                       f"shadowed by the built-in plugin {name!r}"))
            continue
        try:
            rows.append(PluginInfo(name, ep.value, "entry point", _check_class(ep.load(), name)))
        except Exception as exc:
            rows.append(PluginInfo(name, ep.value, "entry point", None, f"{type(exc).__name__}: {exc}"))
    return rows
