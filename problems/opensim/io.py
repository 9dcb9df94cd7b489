"""OpenSim storage files (``.mot`` / ``.sto``): write motions and results, read them back.

Plain text, numpy only, so it works without OpenSim.  Coordinates are written in degrees
(``inDegrees=yes``, OpenSim's convention for rotational coordinates); stresses, activations
and states keep their own units (named in the column labels where we choose them).  A mistake in the user's
files, wherever it is found, is an :class:`InputError` (the OpenSim child prints it on one line).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_storage(path: Path, t_s: np.ndarray, columns: list[str], data: np.ndarray,
                  name: str = "", in_degrees: bool = False) -> None:
    """Write a table (F, C) with a time column; ``.mot`` and ``.sto`` share this format."""
    data = np.asarray(data, dtype=float)
    if data.shape != (len(t_s), len(columns)):
        raise ValueError(f"write_storage: data {data.shape} does not match {len(t_s)} times x "
                         f"{len(columns)} columns")
    lines = [name or Path(path).stem, "version=1", f"nRows={len(t_s)}", f"nColumns={len(columns) + 1}",
             f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(["time", *columns])]
    rows = np.column_stack([t_s, data])
    lines += ["\t".join(f"{v:.12g}" for v in row) for row in rows]
    Path(path).write_text("\n".join(lines) + "\n")


def read_storage(path: Path, increasing: bool = False) -> tuple[dict, list[str], np.ndarray, np.ndarray]:
    """(header dict, column labels without time, time (F,), data (F, C)).  Every row has as many
    numbers as the first and a finite time; ``increasing``: strictly increasing times too (an input
    motion; OpenSim's own outputs may repeat a time, as CMC's states file does)."""
    text = Path(path).read_text().splitlines()
    try:
        end = next(i for i, line in enumerate(text) if line.strip().lower() == "endheader")
    except StopIteration:
        raise ValueError(f"{path}: no 'endheader' line") from None
    header = {}
    for line in text[:end]:
        if "=" in line:
            k, v = line.split("=", 1)
            header[k.strip()] = v.strip()
    # The label row may wrap onto following lines (OpenSim's CMC writes "time" alone, then a
    # tab-led line of labels): take every line up to the first numeric one.
    labels, first = [], end + 1
    while first < len(text) and not _numeric(text[first]):
        labels += text[first].split()
        first += 1
    if not labels or labels[0].lower() != "time":
        raise ValueError(f"{path}: first column must be 'time', got {labels[:1]}")
    seen: dict[str, int] = {}
    for k, label in enumerate(labels):
        if label in seen:  # which copy a reader takes is its own choice (OpenSim the last, a dict the first)
            raise ValueError(f"{path}: column '{label}' appears twice (columns {seen[label] + 1} and {k + 1}); "
                             "keep one")
        seen[label] = k
    rows, numbers = [], []
    for lineno, line in enumerate(text[first:], start=first + 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            bad = next(v for v in line.split() if not _is_float(v))
            raise ValueError(f"{path}: line {lineno}: '{bad[:40]}' is not a number") from None
        if numbers and len(values) != len(numbers[0]):
            raise ValueError(f"{path}: line {lineno} has {len(values)} values, line {rows[0]} has "
                             f"{len(numbers[0])}")
        rows.append(lineno)
        numbers.append(values)
    table = np.array(numbers, dtype=float) if numbers else np.zeros((0, len(labels)))
    if numbers and len(labels) > table.shape[1]:
        # OpenSim's CMC states file breaks "time" across lines ("time", then "e\t..."): the
        # data columns are time and the last labels.
        labels = labels[:1] + labels[len(labels) - table.shape[1] + 1:]
    if numbers and len(labels) != table.shape[1]:
        raise ValueError(f"{path}: {table.shape[1]} values per row, {len(labels)} column labels")
    t = table[:, 0]
    if not np.isfinite(t).all():
        k = int(np.argmax(~np.isfinite(t)))
        raise ValueError(f"{path}: line {rows[k]}: time is {float(t[k])}, not a finite number")
    if increasing and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"{path}: line {rows[k]}: time {t[k]:g} s does not come after {t[k - 1]:g} s")
    return header, labels[1:], t, table[:, 1:]


def _is_float(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def in_degrees(header: dict, path: Path) -> bool:
    """Whether OpenSim reads a storage file's rotational coordinates as degrees: ``inDegrees``
    ``yes``/``y`` (any case); without the line, a ``.mot`` of version < 1; else radians.  A value
    OpenSim would read as radians although it looks like a yes (``true``, ``1``), or any other
    word, is a ValueError: say ``yes`` or ``no``."""
    value = header.get("inDegrees")
    if value is None:
        try:
            version = float(header.get("version", "1"))
        except ValueError:
            version = 1.0
        return Path(path).suffix.lower() == ".mot" and version < 1
    word = value.strip().lower()
    if word in ("yes", "y"):
        return True
    if word in ("no", "n"):
        return False
    raise ValueError(f"inDegrees={value}: OpenSim reads only yes/y as degrees and anything else as radians; "
                     "write inDegrees=yes or inDegrees=no")


def _numeric(line: str) -> bool:
    try:
        float(line.split()[0])
        return True
    except (IndexError, ValueError):
        return False


def write_motion(path: Path, t_s: np.ndarray, q_rad: np.ndarray, coordinates: list[str]) -> None:
    """A coordinates ``.mot`` in degrees, as OpenSim's tools expect."""
    write_storage(path, t_s, list(coordinates), np.degrees(q_rad), name="coordinates", in_degrees=True)


def read_motion(path: Path, coordinates: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(time (F,), q (F, n) in rad) for the named coordinates of a ``.mot``/``.sto``."""
    header, labels, t, data = read_storage(path, increasing=True)
    missing = [c for c in coordinates if c not in labels and not any(lb.endswith(f"/{c}/value") for lb in labels)]
    if missing:
        raise ValueError(f"{path}: no column for {missing} (columns: {labels})")

    def column(c):
        if c in labels:
            return labels.index(c)
        return next(i for i, lb in enumerate(labels) if lb.endswith(f"/{c}/value"))

    q = data[:, [column(c) for c in coordinates]]
    if in_degrees(header, path):
        q = np.radians(q)
    return t, q


EXTERNAL_LOADS = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><ExternalLoads name="hand_load"><objects>
<ExternalForce name="hand_load"><applied_to_body>{body}</applied_to_body>
<force_expressed_in_body>ground</force_expressed_in_body><point_expressed_in_body>{body}</point_expressed_in_body>
<force_identifier>hand_force_v</force_identifier><point_identifier>hand_force_p</point_identifier>
<data_source_name>{data_name}</data_source_name></ExternalForce>
</objects><groups /><datafile>{data_file}</datafile></ExternalLoads></OpenSimDocument>
"""


def write_external_loads(xml_path: Path, t_s: np.ndarray, f_hand_N: np.ndarray, body: str,
                         point_m: np.ndarray) -> Path:
    """The hand load as OpenSim ExternalLoads: an ExternalForce on ``body`` at ``point_m`` (in
    that body's frame), force components in ground (our ``f_hand_N`` convention, so OpenSim
    applies ``E = J_hand^T f_hand`` as our equations do).  Writes ``xml_path`` and its data
    file ``<stem>.mot`` beside it; returns the data file."""
    f_hand_N = np.asarray(f_hand_N, dtype=float)
    if f_hand_N.shape != (len(t_s), 3) or not np.isfinite(f_hand_N).all():
        raise ValueError(f"write_external_loads: f_hand_N must be finite ({len(t_s)}, 3), got {f_hand_N.shape}")
    data_file = Path(xml_path).with_suffix(".mot")
    columns = [f"hand_force_v{a}" for a in "xyz"] + [f"hand_force_p{a}" for a in "xyz"]
    point = np.broadcast_to(np.asarray(point_m, dtype=float), (len(t_s), 3))
    write_storage(data_file, t_s, columns, np.hstack([f_hand_N, point]), name="hand_load")
    Path(xml_path).write_text(EXTERNAL_LOADS.format(body=body, data_name=data_file.stem,
                                                    data_file=data_file.resolve()))
    return data_file


class InputError(ValueError):
    """A problem with the user's files, named in one line."""


def first_line(exc: Exception) -> str:
    """An exception's first line (or its type's name), at most 300 characters: OpenSim's messages run long."""
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]
