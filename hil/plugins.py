"""Finding user code by name: registered entry points, ``MODULE:ATTR`` and ``PATH.py:ATTR``.

One resolver for every extension seam (``--controller`` reads the group ``hil.controllers``, ``--reference`` the
group ``hil.references``). The project's own built-ins are entry points of the same groups (pyproject.toml), so a
plugin package is found exactly as they are.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["PluginError", "Resolved", "registered", "resolve"]


class PluginError(ValueError):
    """A plugin spec that cannot be resolved; the message names the option, the spec and what is allowed."""


@dataclass(frozen=True)
class Resolved:
    """What a spec named: the object, the spec as given, and where it came from (for recordings' metadata)."""

    obj: Any
    spec: str
    origin: str  # "entry point hil.controllers:isdob = hil.controllers.computed_torque:isdob", "file ...", ...


def registered(group: str) -> dict[str, importlib.metadata.EntryPoint]:
    """The names an entry-point group offers, sorted."""
    return dict(_scan(group))


@functools.cache
def _scan(group: str) -> tuple[tuple[str, importlib.metadata.EntryPoint], ...]:
    # Once per process and group: reading every installed distribution's metadata takes ~3 ms, and an experiment's
    # worker resolves a law and a reference per run (a package installed meanwhile counts from the next process).
    eps = importlib.metadata.entry_points(group=group)
    return tuple((ep.name, ep) for ep in sorted(eps, key=lambda e: e.name))


def _from_file(path: Path, attr: str, option: str, spec: str) -> Any:
    if not path.is_file():
        raise PluginError(f"{option}: {spec!r}: no such file {str(path)!r}")
    name = f"hil_plugin_{abs(hash(str(path.resolve()))):x}"
    loader_spec = importlib.util.spec_from_file_location(name, path)
    if loader_spec is None or loader_spec.loader is None:
        raise PluginError(f"{option}: {spec!r}: {str(path)!r} cannot be imported as a Python module")
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[name] = module  # dataclasses and pickling look modules up by name
    try:
        loader_spec.loader.exec_module(module)
    except Exception as exc:  # the user's module failed to import: say where, without our traceback
        del sys.modules[name]
        raise PluginError(f"{option}: {spec!r}: importing {str(path)!r} failed: {type(exc).__name__}: {exc}") from exc
    return _attr(module, attr, option, spec)


def _attr(module: Any, attr: str, option: str, spec: str) -> Any:
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{option}: {spec!r}: {module.__name__} has no attribute {attr!r}") from None
    return obj


def resolve(spec: str, group: str, option: str) -> Resolved:
    """``NAME`` (entry point of ``group``), ``MODULE:ATTR`` or ``PATH.py:ATTR`` -> the object it names."""
    text = spec.strip()
    if not text:
        raise PluginError(f"{option}: an empty value; allowed: a registered name, MODULE:FACTORY or PATH.py:FACTORY")
    head, sep, attr = text.rpartition(":")
    if sep and head.endswith(".py"):
        if not attr:
            raise PluginError(f"{option}: {spec!r}: expected PATH.py:FACTORY, the factory's name is missing")
        path = Path(head).expanduser()
        return Resolved(_from_file(path, attr, option, spec), spec, f"file {path.resolve()}:{attr}")
    if sep and head and attr and not head.endswith(".py"):
        try:
            module = importlib.import_module(head)
        except ImportError as exc:
            raise PluginError(f"{option}: {spec!r}: cannot import module {head!r}: {exc}") from exc
        return Resolved(_attr(module, attr, option, spec), spec, f"module {head}:{attr}")
    names = registered(group)
    if text in names:
        ep = names[text]
        try:
            obj = ep.load()
        except Exception as exc:  # a broken plugin package: name it, do not crash with its traceback
            raise PluginError(f"{option}: {spec!r}: entry point {ep.value!r} failed to load: {exc}") from exc
        return Resolved(obj, spec, f"entry point {group}:{ep.name} = {ep.value}")
    allowed = ", ".join(names) or "(none registered)"
    raise PluginError(
        f"{option}: {spec!r} is not a registered name (registered: {allowed}); "
        "or give MODULE:FACTORY, or PATH.py:FACTORY for a file"
    )
