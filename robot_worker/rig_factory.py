"""Finding and building a lab's rig from the name a person types.

A rig is named by its factory, a callable that returns a ``robot_worker.rig.Rig``:

- ``package.module:make_rig``: a module on the Python path (an installed lab package, or one on
  ``PYTHONPATH``);
- ``path/to/lab_rig.py:make_rig``: a file, for a lab whose rig is one file (``examples/lab_rig.py``);
- ``name``: an entry point ``name`` in the ``foldloop.rigs`` group, which a lab package declares in
  its ``pyproject.toml`` (``[project.entry-points."foldloop.rigs"] ur5-pair = "mylab.rig:make_rig"``).

``foldloop worker --rig`` and ``foldloop rig check`` take it, or read ``FOLDLOOP_RIG``. The factory
takes no arguments, or one: the ``RigSettings`` of the worker (its name and the calibration file
it was given). Every way this can go wrong is an InvalidInput or RigFailed of one line.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from robot_worker.calibration import Calibration
from robot_worker.rig import RIG_METHODS, Rig, RigFailed, missing_methods
from store.errors import InvalidInput

ENTRY_POINT_GROUP = "foldloop.rigs"
ENVIRONMENT_VARIABLE = "FOLDLOOP_RIG"


@dataclass(frozen=True)
class RigSettings:
    """What a factory that takes an argument is given.

    Args:
        worker_id: the worker's name in the store ("rig-check" under ``foldloop rig check``).
        calibration: the validated calibration file the worker was started with, or None.
    """

    worker_id: str
    calibration: Calibration | None = None


def load_factory(spec: str) -> Callable[..., Any]:
    """The callable ``spec`` names (see the module)."""
    spec = spec.strip()
    if not spec:
        raise InvalidInput(f"name a rig: MODULE:FACTORY, FILE.py:FACTORY or an entry point of {ENTRY_POINT_GROUP} "
                           f"(--rig, or {ENVIRONMENT_VARIABLE})")
    if ":" not in spec:
        return _entry_point(spec)
    module_name, _, attribute = spec.rpartition(":")
    module = _module_file(Path(module_name)) if module_name.endswith(".py") else _module(module_name)
    factory = getattr(module, attribute, None)
    if factory is None:
        raise InvalidInput(f"{module_name} has no {attribute!r} (a rig factory: a callable returning a Rig)")
    if not callable(factory):
        raise InvalidInput(f"{spec} is a {type(factory).__name__}, not a callable that returns a rig")
    return factory


def build_rig(spec: str, settings: RigSettings) -> Rig:
    """Call the factory ``spec`` names and check what it returns has every method of ``Rig``."""
    factory = load_factory(spec)
    try:
        rig = factory(settings) if _takes_an_argument(factory) else factory()
    except Exception as error:  # noqa: BLE001 - a lab's code: whatever it raises, say it in one line
        raise RigFailed(f"the rig factory {spec} raised {type(error).__name__}: {error}") from None
    missing = missing_methods(rig)
    if missing:
        raise InvalidInput(f"{spec} returned a {type(rig).__name__}, which lacks {', '.join(missing)} "
                           f"(a rig has {', '.join(RIG_METHODS)}; see robot_worker/rig.py)")
    return rig


def _takes_an_argument(factory: Callable[..., Any]) -> bool:
    """Whether ``factory`` needs (or accepts) one positional argument, the settings."""
    try:
        parameters = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):  # a builtin or C callable without a signature: call it bare
        return False
    positional = [p for p in parameters if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL)]
    return bool(positional)


def _module(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as error:
        if error.name and (name == error.name or name.startswith(error.name + ".")):
            raise InvalidInput(f"no module named {name!r} (install the lab's package, put it on PYTHONPATH, "
                               "or name a file: path/to/rig.py:FACTORY)") from None
        raise RigFailed(f"importing {name} failed: {error}") from None
    except Exception as error:  # noqa: BLE001 - the module's own code raised while importing
        raise RigFailed(f"importing {name} failed: {type(error).__name__}: {error}") from None


def _module_file(path: Path) -> Any:
    if not path.is_file():
        raise InvalidInput(f"no rig file {path}")
    name = f"foldloop_rig_{path.stem}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise InvalidInput(f"{path} cannot be imported as a Python module")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickling look a class's module up by name
    try:
        module_spec.loader.exec_module(module)
    except Exception as error:  # noqa: BLE001 - the file's own code raised while importing
        del sys.modules[name]
        raise RigFailed(f"importing {path} failed: {type(error).__name__}: {error}") from None
    return module


def _entry_point(name: str) -> Callable[..., Any]:
    found = entry_points(group=ENTRY_POINT_GROUP, name=name)
    if not found:
        known = sorted(point.name for point in entry_points(group=ENTRY_POINT_GROUP))
        listed = f"installed: {', '.join(known)}" if known else "none is installed"
        raise InvalidInput(f"no rig named {name!r} in the {ENTRY_POINT_GROUP} entry points ({listed}); "
                           "or name MODULE:FACTORY")
    point = next(iter(found))
    try:
        factory = point.load()
    except Exception as error:  # noqa: BLE001 - the lab package's import raised
        raise RigFailed(f"loading rig {name!r} ({point.value}) failed: {type(error).__name__}: {error}") from None
    if not callable(factory):
        raise InvalidInput(f"rig {name!r} ({point.value}) is a {type(factory).__name__}, not a callable")
    return factory
