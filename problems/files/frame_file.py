"""A problem source of frame problems alone: a ``.npz`` as ``bench export --frames`` writes it (A, b, lb, ub
and the states they were built at, the muscles' and coordinates' names, PCSA; declared actuators with their
per-unit forces), from this suite or from any other tool that writes those keys.  Every method that works on
a problem's own frames runs on it (the per-frame methods open loop, our collocation with the motion
prescribed); nothing that needs a model (a forward simulation, OpenSim's tools, joint loads) does.

:func:`export_frames` writes such a file from any problem.  Declared in a problem file with
``model = "frames.npz"`` (and optionally ``start_s``/``end_s``: the frames inside that window).  The file is
read with ``allow_pickle=False``: a file someone sends runs no code."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from problems.errors import UsageError
from problems.protocol import ACTUATORS_IN_MODEL

#: Keys every frames file has, and what each is.
REQUIRED = {"t": "time (F,) s", "q": "coordinates (F, n) rad", "qd": "speeds (F, n) rad/s",
            "qdd": "desired accelerations (F, n) rad/s^2", "A": "(F, n, m + k) rad/s^2 per N/cm^2",
            "b": "(F, n) rad/s^2", "lb": "(F, m + k) N/cm^2", "ub": "(F, m + k) N/cm^2",
            "pcsa": "(m,) cm^2", "muscles": "(m,) names", "dofs": "(n,) names"}


@dataclass(frozen=True)
class FrameFileSource:
    path: str  # absolute path of the .npz
    start_s: float | None = None
    end_s: float | None = None
    kind: str = "frames"
    digest: str = ""

    @classmethod
    def make(cls, path, start_s=None, end_s=None) -> "FrameFileSource":
        path = Path(path)
        if not path.is_file():
            raise UsageError(f"{path}: no such frames file")
        fields = {"path": str(path.resolve()), "start_s": None if start_s is None else float(start_s),
                  "end_s": None if end_s is None else float(end_s)}
        digest = hashlib.sha256(path.read_bytes() + repr(sorted(fields.items())).encode()).hexdigest()[:20]
        source = cls(**fields, digest=digest)
        read_frames(source)  # every mistake in the file is found now
        return source

    def as_dict(self) -> dict:
        return asdict(self)


#: Optional per-frame terms and their shapes after the frame axis (n coordinates, m muscles).
OPTIONAL = {"f_hand": lambda n, m: (3,), "M": lambda n, m: (n, n), "bias": lambda n, m: (n,),
            "R": lambda n, m: (n, m), "L": lambda n, m: (m,), "Ldot": lambda n, m: (m,), "qdd_ge": lambda n, m: (n,),
            "f_L": lambda n, m: (m,), "f_V": lambda n, m: (m,), "cos_alpha": lambda n, m: (m,)}
#: The most a frames file may hold uncompressed (bytes): a larger one is refused before it is read.
MAX_BYTES = 8 * 2 ** 30


def _load(path: Path) -> dict:
    """The arrays of the file that a frames problem reads (nothing else is decompressed), refused in one line
    where the file is not a zip of plain arrays or would hold more than :data:`MAX_BYTES` uncompressed."""
    import zipfile

    wanted = {*REQUIRED, *OPTIONAL, "actuators", "actuator_force_per_unit", "actuator_units"}
    try:
        with zipfile.ZipFile(path) as zf:
            size = sum(i.file_size for i in zf.infolist() if i.filename.removesuffix(".npy") in wanted)
        if size > MAX_BYTES:
            raise UsageError(f"{path}: its arrays would take {size / 2 ** 30:.1f} GiB uncompressed (at most "
                             f"{MAX_BYTES / 2 ** 30:g} GiB read)")
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files if k in wanted}
    except UsageError:
        raise
    except Exception as exc:  # not a zip of arrays (zipfile, numpy), an array of objects (pickled), a damaged file
        raise UsageError(f"{path}: not a frames .npz of plain arrays ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None


def _numbers(path: Path, data: dict, key: str) -> np.ndarray:
    value = np.asarray(data[key])
    if value.dtype.kind not in "biuf":  # text, objects, complex numbers: not a real number array
        raise UsageError(f"{path}: '{key}' holds {value.dtype} values, not real numbers")
    return value.astype(float)


def _names(path: Path, data, key: str, unique: bool = True) -> tuple[str, ...]:
    value = np.asarray(data[key])
    if value.ndim != 1 or value.dtype.kind not in "US":
        raise UsageError(f"{path}: '{key}' must be a list of names (a 1-D array of text), got {value.dtype} "
                         f"of shape {value.shape}")
    names = tuple(str(x) for x in value)
    if unique and len(set(names)) != len(names):
        raise UsageError(f"{path}: '{key}' names {sorted({x for x in names if names.count(x) > 1})[0]!r} twice")
    return names


def read_frames(source: FrameFileSource):
    """The :class:`problems.frames.FrameSet` in the file (inside the source's window), every array checked;
    any mistake is a UsageError in one line naming the file and the key."""
    from problems.frames import FrameSet, check_problem_arrays

    path = Path(source.path)
    data = _load(path)
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise UsageError(f"{path}: no {', '.join(missing)} (a frames file has {', '.join(REQUIRED)}: "
                         "what `bench export --frames` writes)")
    t = _numbers(path, data, "t")
    if t.ndim != 1:
        raise UsageError(f"{path}: 't' must be one time per frame (1-D), got shape {t.shape}")
    muscles, dofs = _names(path, data, "muscles"), _names(path, data, "dofs")
    if not muscles:
        raise UsageError(f"{path}: 'muscles' is empty (a file written by an earlier `bench export` of the "
                         "built-in arm: export it again)")
    actuators = _names(path, data, "actuators") if "actuators" in data else ()
    F, n, m, k = t.size, len(dofs), len(muscles), len(actuators)
    shapes = {"q": (F, n), "qd": (F, n), "qdd": (F, n), "A": (F, n, m + k), "b": (F, n), "lb": (F, m + k),
              "ub": (F, m + k), "pcsa": (m,)}
    shapes.update({key: (F, *shape(n, m)) for key, shape in OPTIONAL.items() if key in data})
    if k:
        if "actuator_force_per_unit" not in data:
            raise UsageError(f"{path}: {k} actuators and no 'actuator_force_per_unit' (their force per unit)")
        shapes["actuator_force_per_unit"] = (k,)
    values = {key: _numbers(path, data, key) for key in shapes}
    for key, shape in shapes.items():
        if values[key].shape != shape:
            raise UsageError(f"{path}: '{key}' has shape {values[key].shape}, expected {shape} ({F} frames, "
                             f"{n} coordinates, {m} muscles, {k} actuators)")
    # one unit per actuator, shared by many: "Nm" (a torque) or "N" (a force)
    units = _names(path, data, "actuator_units", unique=False) if k and "actuator_units" in data else ()
    if units and len(units) != k:
        raise UsageError(f"{path}: 'actuator_units' has {len(units)} entries for {k} actuators")
    odd = sorted(set(units) - {"Nm", "N"})
    if odd:
        raise UsageError(f"{path}: 'actuator_units' holds {odd[0]!r}; each actuator's unit is 'Nm' (a torque) or "
                         f"'N' (a force)")
    if F == 0 or not np.isfinite(t).all() or not np.all(np.diff(t) > 0):
        raise UsageError(f"{path}: 't' must be finite times that increase ({F} given)")
    for key in ("q", "qd", "qdd", "pcsa"):
        if not np.isfinite(values[key]).all():
            raise UsageError(f"{path}: '{key}' holds NaN or inf")
    if not (values["pcsa"] > 0).all():
        raise UsageError(f"{path}: 'pcsa' must be > 0 for every muscle (cm^2)")
    keep = np.ones(F, dtype=bool)
    if source.start_s is not None:
        keep &= t >= source.start_s - 1e-9
    if source.end_s is not None:
        keep &= t <= source.end_s + 1e-9
    if not keep.any():
        raise UsageError(f"{path}: no frame inside the window {source.start_s}-{source.end_s} s "
                         f"(its frames: {t[0]:g}-{t[-1]:g} s)")

    def arr(key):
        if key in values:
            return np.ascontiguousarray(values[key][keep])
        return np.full((int(keep.sum()), *OPTIONAL[key](n, m)), np.nan)  # a term the file does not give: unknown

    A, b, lb, ub = arr("A"), arr("b"), arr("lb"), arr("ub")
    check_problem_arrays(A, b, lb, ub, where=str(path))  # a FrameError (a UsageError) naming array and frame
    return FrameSet(t_s=t[keep], q_rad=arr("q"), qd_rad_s=arr("qd"), qdd_rad_s2=arr("qdd"), f_hand_N=arr("f_hand"),
                    A=A, b=b, lb=lb, ub=ub, muscles=muscles, dofs=dofs, actuators=actuators,
                    actuator_force_per_unit=values.get("actuator_force_per_unit"), actuator_units=units,
                    M_kgm2=arr("M"), bias_Nm=arr("bias"), R_m=arr("R"), L_m=arr("L"), Ldot_m_s=arr("Ldot"),
                    qdd_ge_rad_s2=arr("qdd_ge"), f_L=arr("f_L"), f_V=arr("f_V"), cos_alpha=arr("cos_alpha"),
                    pcsa_cm2=values["pcsa"])


@dataclass(frozen=True, eq=False)
class FrameFileProblem:
    """A problem that is its frames: no model (``model`` is None), no motion to simulate."""

    name: str
    source: FrameFileSource
    params: tuple = ()
    model = None
    motion = None
    frame_only = False
    #: its model is its frames: its declared actuators are in it (our collocation transcribes them)
    capabilities = frozenset({ACTUATORS_IN_MODEL})

    @property
    def description(self) -> str:
        return f"frame problems from {Path(self.source.path).name}"

    @cached_property
    def _frames(self):
        return read_frames(self.source)

    def frames(self):
        return self._frames

    def warnings(self) -> tuple[str, ...]:
        return ()

    @property
    def actuators(self) -> tuple[str, ...]:
        return self._frames.actuators

    @property
    def has_lower_bounds(self) -> bool:
        return bool((self._frames.lb != 0).any())


class FrameFile:
    """The problem source of ``.npz`` frames files (``problems.registry``)."""

    kind = "frames"
    description = "frame problems in a .npz (bench export --frames): the methods on a problem's own frames run"
    suffixes = (".npz",)
    keys = frozenset({"start_s", "end_s"})
    entry_paths = ("path",)
    requires = frozenset()
    needs_opensim = False

    def entry(self, table: dict, files: dict[str, Path], where: str) -> dict:
        try:
            return FrameFileSource.make(files["model"], table.get("start_s"), table.get("end_s")).as_dict()
        except UsageError as exc:
            raise UsageError(f"{where}: {exc}") from None

    def problem(self, name: str, entry: dict):
        return FrameFileProblem(name, FrameFileSource(**{k: v for k, v in entry.items() if k != "kind"}))

    def changed_since(self, entry: dict) -> str | None:
        now = FrameFileSource.make(entry["path"], entry.get("start_s"), entry.get("end_s"))
        return None if now.digest == entry.get("digest") else "changed"

    def joint_loads(self, files: dict, name: str):
        return None


def export_frames(problem, path: Path) -> None:
    """Write ``t, q, qd, qdd, M, R, L, A, b, ub, pcsa, muscles, dofs`` (and more: the muscles' f_L, f_V and
    cos(alpha) at each frame) to exactly ``path``.  A and lb/ub include the problem's declared actuators (named
    in ``actuators``, their columns after the muscles', ``actuator_force_per_unit`` into ``actuator_units``).
    Read back as a problem by a problem file with ``model = "<path>"`` (:mod:`problems.files.frame_file`)."""
    fs = problem.frames()
    # the built-in arm's frames leave their names empty (its own): written out here, so the file stands alone
    data = problem.model.data if problem.model is not None else None
    muscles = fs.muscles or (data.muscle_names if data is not None else ())
    dofs = fs.dofs or (data.coordinates if data is not None else ())
    extra = {}
    if fs.actuators:
        extra = {"actuators": np.array(fs.actuators), "actuator_force_per_unit": fs.actuator_force_per_unit,
                 "actuator_units": np.array(fs.actuator_units or ("Nm",) * len(fs.actuators))}
    with open(path, "wb") as fh:  # a file object: numpy adds no ".npz" to the name
        np.savez_compressed(
            fh, t=fs.t_s, q=fs.q_rad, qd=fs.qd_rad_s, qdd=fs.qdd_rad_s2, M=fs.M_kgm2, R=fs.R_m,
            L=fs.L_m, Ldot=fs.Ldot_m_s, A=fs.A, b=fs.b, lb=fs.lb, ub=fs.ub, qdd_ge=fs.qdd_ge_rad_s2,
            bias=fs.bias_Nm, f_hand=fs.f_hand_N, pcsa=fs.pcsa_cm2, f_L=fs.f_L, f_V=fs.f_V, cos_alpha=fs.cos_alpha,
            muscles=np.array(muscles), dofs=np.array(dofs), **extra,
        )
