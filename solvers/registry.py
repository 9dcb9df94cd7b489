"""The one registry of methods.  A module that defines methods lists them in ``METHODS``;
adding a method is that module plus its name in :data:`BUILTIN` (or one call of
:func:`register_module` / :func:`register`)."""

from __future__ import annotations

import importlib
from dataclasses import is_dataclass

from problems.errors import UsageError
from solvers.kernels.qp import UnknownBackendError
from solvers.method import Method, PerFrameMethod

#: Modules whose ``METHODS`` are registered on first use, in this order.
BUILTIN = [
    "solvers.static_methods",
    "solvers.opensim.so",
    "solvers.opensim.moco_inverse",
    "solvers.opensim.cmc",
    "solvers.trajectory.collocation_method",
    "solvers.joint_load",
]

_METHODS: dict[str, Method] = {}
_LOADED: list[bool] = []
#: Modules registered beyond BUILTIN (so that a worker process can register them too), and
#: methods registered as objects only (those run in the harness's own process).
_EXTRA_MODULES: dict[str, tuple[str, ...]] = {}
_OBJECT_ONLY: set[str] = set()


class UnknownSolverError(UsageError):
    pass


def register(method: Method) -> Method:
    """Add a method (its ``name`` must be new, or the same object again)."""
    for attr in ("name", "backends", "modes", "run"):
        if not hasattr(method, attr):
            raise TypeError(f"{method!r} is not a Method: it has no '{attr}' (see solvers.method.Method)")
    _ensure()  # the suite's own first: a plugin's section is checked against theirs
    old = _METHODS.get(method.name)
    if old is not None and old is not method:
        raise ValueError(f"a method named '{method.name}' is already registered")
    owned = _owners(exclude=method.name)
    for section, cls in dict(getattr(method, "sections", {}) or {}).items():
        if not isinstance(section, str) or not section.isidentifier() or section.startswith("_"):
            raise ValueError(f"method '{method.name}': a settings section is named like a Python identifier, "
                             f"not starting with '_' (got {section!r})")
        if section in HARNESS_NAMES:
            raise ValueError(f"method '{method.name}' declares a settings section '{section}', a name the "
                             f"harness's own settings use ({', '.join(HARNESS_NAMES)})")
        if not isinstance(cls, type) or not is_dataclass(cls):
            raise ValueError(f"method '{method.name}': its settings section '{section}' must be a dataclass "
                             f"(got {cls!r})")
        if section in owned and owned[section][1] is not cls:
            raise ValueError(f"method '{method.name}' declares the settings section '{section}' as "
                             f"{cls.__qualname__}, which '{owned[section][0]}' declares as "
                             f"{owned[section][1].__qualname__}")
    _METHODS[method.name] = method
    _OBJECT_ONLY.add(method.name)
    return method


def register_module(module_name: str) -> list[Method]:
    """Import a module and register every method in its ``METHODS`` list and every problem source in its
    ``SOURCES`` list (``problems.registry``); a module needs one of them."""
    module = importlib.import_module(module_name)
    methods = getattr(module, "METHODS", None)
    sources = getattr(module, "SOURCES", None)
    if methods is None and sources is None:
        raise ValueError(f"module '{module_name}' has no METHODS list (nor a SOURCES list of problem sources)")
    if sources is not None:
        from problems.registry import register_source

        for source in sources:
            register_source(source)
    out = [register(m) for m in methods or ()]
    _OBJECT_ONLY.difference_update(m.name for m in out)
    if module_name not in BUILTIN:
        _EXTRA_MODULES[module_name] = tuple(m.name for m in out)
    return out


def extra_modules() -> list[str]:
    """Modules registered beyond :data:`BUILTIN` whose methods are still registered, in order
    (a worker process registers them too)."""
    return [mod for mod, names in _EXTRA_MODULES.items()
            if not names or any(_METHODS.get(n) is not None for n in names)]  # (no names: a module of sources)


def plugin_names() -> list[str]:
    """Methods registered beyond the suite's own modules (a plugin's, an entry point's, a test's), in order."""
    _ensure()
    builtin = {m.name for mod in BUILTIN for m in getattr(importlib.import_module(mod), "METHODS", ())}
    return [n for n in _METHODS if n not in builtin]


def importable(name: str) -> bool:
    """Whether a worker process can find this method by importing modules (not an object
    registered by :func:`register` alone)."""
    get_method(name)
    return name not in _OBJECT_ONLY


def per_frame(solver_class, backends: dict | None = None) -> PerFrameMethod:
    """A per-frame solver class (``name``, ``description``, ``setup``, ``solve_frame``,
    ``solve_frames``; constructed without arguments, or with ``backend=``) as a Method."""
    table = backends or getattr(solver_class, "backends", None) or {"default": solver_class.description}

    def make(backend: str, settings: dict):
        return solver_class(backend=backend) if backends or hasattr(solver_class, "backends") else solver_class()

    return PerFrameMethod(name=solver_class.name, description=solver_class.description, factory=make,
                          backend_table=table)


#: The entry-point group through which an installed package adds methods: each entry names a
#: module with a ``METHODS`` list (``[project.entry-points."redundancy_bench.methods"]`` in its
#: pyproject.toml, e.g. ``mine = "my_package.methods"``).
ENTRY_POINTS = "redundancy_bench.methods"


def load_plugin(module_name: str, where: str = "--plugin") -> list[Method]:
    """Register the methods of a user's module (``--plugin``, or an entry point): an import
    error or a module without ``METHODS`` is a UsageError naming it."""
    if module_name in _EXTRA_MODULES:
        return [_METHODS[n] for n in _EXTRA_MODULES[module_name] if n in _METHODS]
    try:
        return register_module(module_name)
    except ImportError as exc:
        raise UsageError(f"{where} {module_name}: cannot import it ({exc})") from None
    except (ValueError, TypeError) as exc:
        raise UsageError(f"{where} {module_name}: {exc}") from None


def _entry_point_plugins() -> None:
    """Every installed package's methods (the :data:`ENTRY_POINTS` group); a broken one is named
    in a warning and left out, so that one bad plugin does not stop the suite."""
    import sys
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINTS):
        try:
            load_plugin(ep.module, where=f"entry point '{ep.name}' ({ENTRY_POINTS})")
        except UsageError as exc:
            print(f"warning: {exc}; its methods are left out", file=sys.stderr)


def _ensure() -> None:
    if not _LOADED:
        _LOADED.append(True)
        for name in BUILTIN:
            register_module(name)
        _entry_point_plugins()


def methods() -> dict[str, Method]:
    _ensure()
    return dict(_METHODS)


#: Top-level names of the harness's own settings (``bench.harness.settings.Settings``): no method's section.
HARNESS_NAMES = ("tracking", "problem", "active_threshold_Ncm2", "reserve_weight", "case_time_limit_s",
                 "problem_files", "method_sections", "section", "names", "to_dict", "with_overrides", "from_dict")


def _owners(exclude: str = "") -> dict[str, tuple[str, type]]:
    """Each declared settings section: the first method that declares it, and its type."""
    out: dict[str, tuple[str, type]] = {}
    for name, method in _METHODS.items():
        if name != exclude:
            for section, cls in dict(getattr(method, "sections", {}) or {}).items():
                out.setdefault(section, (name, cls))
    return out


def settings_sections() -> dict[str, type]:
    """Every registered method's settings sections, name -> dataclass, in the order they were registered."""
    _ensure()
    return {section: cls for section, (_, cls) in _owners().items()}


def get_method(name: str) -> Method:
    _ensure()
    if name not in _METHODS:
        raise UnknownSolverError(f"unknown solver '{name}' (valid: {', '.join(_METHODS)})")
    return _METHODS[name]


def backends_for(name: str) -> list[str]:
    """Valid backends of a method, the default first."""
    return list(get_method(name).backends)


def check_case(name: str, backend: str, mode: str) -> Method:
    """The method, once its backend and mode are known to be valid (else a message listing
    the valid ones)."""
    method = get_method(name)
    valid = list(method.backends)
    if backend not in valid:
        raise UnknownBackendError(f"unknown backend '{backend}' for {name} (valid: {', '.join(valid)})")
    if mode not in method.modes:
        raise UsageError(f"{name} has no mode '{mode}' (valid: {', '.join(method.modes)})")
    return method


def distinct_backends(name: str) -> tuple[str, ...]:
    """The backends of a method that solve another problem than its first one (``distinct_backends``:
    muscle physiology, another transcription); () for a method not registered here."""
    try:
        return tuple(getattr(get_method(name), "distinct_backends", ()) or ())
    except UnknownSolverError:
        return ()


def primary_backend(name: str) -> str | None:
    """The backend that stands for a method (its first, the default) in per-case plots and
    OpenSim exports; None for a method not registered here (e.g. a plugin not loaded)."""
    try:
        return next(iter(get_method(name).backends), None)
    except UnknownSolverError:
        return None
