"""A measured joint contact force a problem may carry (an instrumented implant), and how a row is scored on it.

A problem from OpenSim files may name a file of measured force (``.csv`` with a header row, or ``.sto``/``.mot``)
with the column to compare, the joint whose reaction it is compared with, the quantity (``resultant``: the
magnitude of the reaction force on the joint's child; or one component ``fx``/``fy``/``fz`` in the child's
frame), and the file's time base: seconds on the motion's clock, or ``percent`` of the trial's time range
(the motion file's first to last time, as the Grand Challenge curves are given).  A body mass turns N
into body weight (BW = mass x 9.81 N); the model's total mass by default.  Every mistake is refused in one
line when the problem is read: a file that is absent or unreadable, a column it lacks, a value that is
not finite, times that do not increase, a joint the model lacks, a time base or quantity not known, a
measurement that does not overlap the problem's frames, a body mass that is not a positive number.

Scoring, as the paper scores a knee force (Modenese et al. 2021; ``../shared/opensim-models/SOURCES.md``):
each predicted component of the reaction force is resampled (linearly) to the measured times that lie
within the row's certified frames, then the resultant is taken; against the measured values in BW:
RMSE, Pearson r and R² = 1 - SS_res / SS_tot, and the peak's value and time, predicted less measured.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from problems.errors import UsageError

QUANTITIES = ("resultant", "fx", "fy", "fz")
TIME_BASES = ("s", "percent")
SUFFIXES = (".csv", ".sto", ".mot")
#: g (m/s^2): body weight (BW) is the body mass times this.
GRAVITY_M_S2 = 9.81
#: The fewest measured samples within a problem's frames that a comparison is made on.
MIN_SAMPLES = 3
#: A measured sample at most this far (s) outside a row's first or last frame is compared with that frame's
#: value (a filtered motion's frames are resampled a few 1e-7 s off the file's own first and last times).
EDGE_S = 1e-5


def model_joints(model: Path) -> list[str]:
    """The joints an OpenSim model file names (4.x: its JointSet; 3.x: each body's Joint), read as XML."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(model).getroot()
    except (ET.ParseError, LookupError, UnicodeError, ValueError, RecursionError, OSError) as exc:
        raise UsageError(f"{model}: not an XML file ({exc})") from None
    found = [j.get("name") for j in root.findall(".//JointSet/objects/*")]
    found += [j.get("name") for j in root.findall(".//Body/Joint/*")]
    return [n for n in found if n]


def _table(path: Path) -> tuple[list[str], np.ndarray]:
    """(column labels, values (rows, columns)) of a .csv with a header row, or of an OpenSim .sto/.mot
    (time then its columns)."""
    if path.suffix.lower() == ".csv":
        import csv

        try:
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise UsageError(f"{path}: not a readable CSV file ({exc})") from None
        if len(rows) < 2:
            raise UsageError(f"{path}: a header row and at least one row of numbers are needed")
        labels = [c.strip() for c in rows[0]]
        try:
            values = np.array([[float(v) for v in r] for r in rows[1:] if r], dtype=float)
        except ValueError as exc:
            raise UsageError(f"{path}: a value is not a number ({exc})") from None
        if values.ndim != 2 or values.shape[1] != len(labels):
            raise UsageError(f"{path}: rows of unequal length (the header has {len(labels)} columns)")
        return labels, values
    from problems.opensim.io import read_storage

    try:
        _, labels, t, data = read_storage(path)
    except ValueError as exc:
        raise UsageError(f"{path}: not a readable storage file ({str(exc).splitlines()[0][:200]})") from None
    return ["time", *labels], np.column_stack([t, data])


@dataclass(frozen=True)
class ContactSource:
    """Where a problem's measured contact force comes from; checked when made."""

    file: str
    joint: str
    column: str
    quantity: str = "resultant"
    time_base: str = "s"
    time_column: str | None = None  # default: the file's first column
    foot_off_s: float | None = None  # stance | swing, for the figure (on the motion's clock; without the key:
    # from the measured side's ground reaction, foot_off_from_loads)

    @classmethod
    def make(cls, file, joint, column, model, trial_s: tuple[float, float], window_s: tuple[float, float],
             quantity: str = "resultant", time_base: str = "s", time_column: str | None = None,
             foot_off_s: float | None = None) -> "ContactSource":
        file = Path(file).expanduser()
        if not file.is_file():
            raise UsageError(f"{file}: no such contact-force file")
        if file.suffix.lower() not in SUFFIXES:
            raise UsageError(f"{file}: a contact-force file should end in {' or '.join(SUFFIXES)}")
        if quantity not in QUANTITIES:
            raise UsageError(f"contact quantity '{quantity}' is not one of {', '.join(QUANTITIES)}")
        if time_base not in TIME_BASES:
            raise UsageError(f"contact time base '{time_base}' is not one of {', '.join(TIME_BASES)}")
        joints = model_joints(Path(model))
        if joint not in joints:
            raise UsageError(f"{model}: no joint named '{joint}' for the contact force (its joints: "
                             f"{', '.join(joints)})")
        if foot_off_s is not None and not math.isfinite(foot_off_s):
            raise UsageError(f"foot_off_s must be a finite time (s), got {foot_off_s}")
        source = cls(str(file.resolve()), str(joint), str(column), quantity, time_base, time_column,
                     None if foot_off_s is None else float(foot_off_s))
        measured = source.load(trial_s)
        inside = (measured.t_s >= window_s[0] - EDGE_S) & (measured.t_s <= window_s[1] + EDGE_S)
        if inside.sum() < MIN_SAMPLES:
            raise UsageError(f"{file}: {int(inside.sum())} measured sample(s) within the problem's frames "
                             f"({window_s[0]:g}-{window_s[1]:g} s; the measurement covers {measured.t_s[0]:g}-"
                             f"{measured.t_s[-1]:g} s on the motion's clock); at least {MIN_SAMPLES} are needed")
        return source

    def as_dict(self) -> dict:
        return asdict(self)

    def load(self, trial_s: tuple[float, float]) -> "Contact":
        """The measurement on the motion's clock (``trial_s``: the motion file's first and last time, what a
        percent time base is of)."""
        path = Path(self.file)
        labels, values = _table(path)
        time_column = self.time_column or labels[0]
        for col in (time_column, self.column):
            if col not in labels:
                raise UsageError(f"{path}: no column '{col}' (its columns: {', '.join(labels)})")
        t = values[:, labels.index(time_column)]
        f = values[:, labels.index(self.column)]
        for what, v in (("time", t), (self.column, f)):
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise UsageError(f"{path}: {what} value not finite at row {int(bad[0]) + 2}")
        if np.any(np.diff(t) <= 0):
            raise UsageError(f"{path}: times do not increase (row {int(np.argmax(np.diff(t) <= 0)) + 3})")
        if self.time_base == "percent":
            t = trial_s[0] + t / 100.0 * (trial_s[1] - trial_s[0])
        return Contact(file=str(path), joint=self.joint, column=self.column, quantity=self.quantity, t_s=t,
                       force_N=f, foot_off_s=self.foot_off_s)


@dataclass(frozen=True, eq=False)
class Contact:
    """A measured contact force (N) at its times on the motion's clock."""

    file: str
    joint: str
    column: str
    quantity: str
    t_s: np.ndarray
    force_N: np.ndarray
    foot_off_s: float | None = None

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """The measurement interpolated to times (NaN outside its range), for tables and figures."""
        return np.interp(t_s, self.t_s, self.force_N, left=np.nan, right=np.nan)

    def predicted(self, t_s: np.ndarray, force_xyz_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The row's quantity at the measured times within its frames with a force (``force_xyz_N`` (F, 3) on
        the joint's child, NaN where the row has none): each component resampled linearly to those times,
        then the resultant (or the component).  Returns (indices of the measured samples, predicted N)."""
        t_s = np.asarray(t_s, dtype=float)
        ok = np.isfinite(force_xyz_N).all(axis=1)
        if ok.sum() < 2:
            return np.zeros(0, dtype=int), np.zeros(0)
        # a measured time is compared where both frames around it have a force (never across a gap of
        # uncertified frames), or within EDGE_S of a first or last frame that has one
        inside = (self.t_s >= t_s[0] - EDGE_S) & (self.t_s <= t_s[-1] + EDGE_S)
        right = np.clip(np.searchsorted(t_s, self.t_s, side="left"), 0, t_s.size - 1)
        left = np.clip(right - 1, 0, t_s.size - 1)
        exact = np.abs(t_s[right] - self.t_s) <= EDGE_S
        both = ok[left] & ok[right]
        near = exact & ok[right]
        first_last = ((np.abs(self.t_s - t_s[0]) <= EDGE_S) & ok[0]) | ((np.abs(self.t_s - t_s[-1]) <= EDGE_S) & ok[-1])
        inside = np.flatnonzero(inside & (both | near | first_last))
        t_ok = t_s[ok]
        comps = np.column_stack([np.interp(self.t_s[inside], t_ok, force_xyz_N[ok, c]) for c in range(3)])
        if self.quantity == "resultant":
            return inside, np.linalg.norm(comps, axis=1)
        return inside, comps[:, "xyz".index(self.quantity[1])]


def scores(measured_BW: np.ndarray, predicted_BW: np.ndarray, t_s: np.ndarray) -> dict:
    """RMSE, Pearson r, R² = 1 - SS_res / SS_tot, and the peak's value and time errors (predicted less
    measured) of a prediction against a measurement at the same times (BW)."""
    y, p = np.asarray(measured_BW, dtype=float), np.asarray(predicted_BW, dtype=float)
    res = p - y
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r = float(np.corrcoef(y, p)[0, 1]) if y.size > 1 and np.std(y) > 0 and np.std(p) > 0 else np.nan
    return {"rmse_BW": float(np.sqrt(np.mean(res ** 2))), "r": r,
            "r2": 1.0 - float(np.sum(res ** 2)) / ss_tot if ss_tot > 0 else np.nan,
            "peak_BW": float(p.max()), "peak_measured_BW": float(y.max()),
            "peak_error_BW": float(p.max() - y.max()),
            "peak_dt_s": float(t_s[int(np.argmax(p))] - t_s[int(np.argmax(y))])}


#: The entries of a problem's source that are scored against, not part of its frames.
DATA_KEYS = ("emg", "contact", "joints", "body_mass_kg")


def trial_range(source: dict) -> tuple[tuple[float, float], tuple[float, float]]:
    """(the motion file's first and last time, the problem's window) of a problem from OpenSim files."""
    from problems.opensim.problem import _check_motion_values

    t = _check_motion_values(Path(source["motion"]))
    window = (t[0] if source.get("start_s") is None else source["start_s"],
              t[-1] if source.get("end_s") is None else source["end_s"])
    return (float(t[0]), float(t[-1])), (float(window[0]), float(window[1]))


def add_joint_data(entry: dict, where: str, joints=None, body_mass_kg=None, contact_force=None,
                   contact_joint=None, contact_column=None, contact_quantity="resultant", contact_time="s",
                   contact_time_column=None, foot_off_s=None) -> dict:
    """A problem's entry with the joints its loads are reported at, the body mass BW is of, and a measured
    contact force, each checked (``where`` names the problem in a message)."""
    if joints is not None:
        if not (isinstance(joints, (list, tuple)) and joints and all(isinstance(j, str) and j for j in joints)):
            raise UsageError(f"{where}: 'joints' is a list of joint names, got {joints!r}")
        known = model_joints(Path(entry["model"]))
        unknown = [j for j in joints if j not in known]
        if unknown:
            raise UsageError(f"{where}: no joint named {', '.join(unknown)} in {entry['model']} (its joints: "
                             f"{', '.join(known)})")
        entry["joints"] = list(joints)
    if body_mass_kg is not None:
        if isinstance(body_mass_kg, bool) or not (isinstance(body_mass_kg, (int, float)) and
                                                  math.isfinite(body_mass_kg) and body_mass_kg > 0):
            raise UsageError(f"{where}: the body mass must be a positive number of kg, got {body_mass_kg!r}")
        entry["body_mass_kg"] = float(body_mass_kg)
    given = {"contact_joint": contact_joint, "contact_column": contact_column}
    if contact_force is None:
        extra = [k for k, v in given.items() if v is not None]
        if extra:
            raise UsageError(f"{where}: {', '.join(extra)} without a contact-force file")
        return entry
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise UsageError(f"{where}: a contact-force file needs {' and '.join(missing)} (the joint whose reaction it "
                         "is compared with, the file's column to compare)")
    if joints is not None and contact_joint not in joints:
        entry["joints"] = [*entry["joints"], contact_joint]
    trial, window = trial_range(entry)
    if foot_off_s is None and entry.get("external_loads") and entry.get("external_loads_data"):
        foot_off_s = foot_off_from_loads(Path(entry["external_loads"]), Path(entry["external_loads_data"]),
                                         contact_joint, window)  # None where the loads do not tell
    try:
        source = ContactSource.make(contact_force, contact_joint, contact_column, entry["model"], trial, window,
                                    contact_quantity, contact_time, contact_time_column, foot_off_s)
    except UsageError as exc:
        raise UsageError(f"{where}: {exc}") from None
    entry["contact"] = source.as_dict()
    return entry


#: A foot is on the ground while its vertical ground reaction is above this (N).
CONTACT_N = 20.0


def foot_off_from_loads(external_loads: Path, data: Path, joint: str, window_s: tuple[float, float]) -> float | None:
    """The measured side's foot-off from its ground reaction: the ExternalForce applied to a body (the one whose
    body's side suffix, ``_l``/``_r``, is the joint's; for a joint without a side, the only one), its vertical
    force (``<id>y``) falling
    below :data:`CONTACT_N` for the first time within the window; None where that cannot be told."""
    import xml.etree.ElementTree as ET

    from problems.opensim.io import read_storage

    try:
        root = ET.parse(external_loads).getroot()
    except (ET.ParseError, OSError, ValueError):
        return None
    forces = [(f.findtext("applied_to_body", "").strip(), f.findtext("force_identifier", "").strip(),
               f.findtext("force_expressed_in_body", "ground").strip()) for f in root.iter("ExternalForce")]
    forces = [f for f in forces if f[0] and f[0] != "ground" and f[1] and f[2] == "ground"]
    side = joint.rsplit("_", 1)[-1] if "_" in joint else ""
    if side in ("l", "r"):  # a sided joint: its own side's plate only
        forces = [f for f in forces if f[0].endswith(f"_{side}")]
    if len(forces) != 1:
        return None
    try:
        _, labels, t, values = read_storage(Path(data))
    except (ValueError, OSError):
        return None
    column = f"{forces[0][1]}y"
    if column not in labels:
        return None
    inside = (t >= window_s[0] - EDGE_S) & (t <= window_s[1] + EDGE_S)
    t, on = t[inside], values[inside, labels.index(column)] > CONTACT_N
    off = np.flatnonzero(on[:-1] & ~on[1:])
    return float(t[off[0] + 1]) if off.size else None


def contact_of(entry: dict) -> Contact | None:
    """The measured contact force of a problem's entry, on the motion's clock, or None."""
    if not entry.get("contact"):
        return None
    trial, _ = trial_range(entry)
    return ContactSource(**entry["contact"]).load(trial)
