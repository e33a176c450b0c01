"""Timed SE(2) trajectories in UTM: the container, CSV/TUM files, interpolation and association.

Convention:
    Poses are (x, y, θ) in the map frame: UTM easting/northing in metres, heading θ in radians
    counter-clockwise from east, wrapped to [-π, π). Everything is float64 on the host — UTM values
    are 10^5–10^7 m and timestamps ~10^9 s, which float32 cannot hold to the metre or the second.

File formats:
    * Our CSV: a header row naming the columns, then one pose per row. Required columns are
      ``t`` (s), ``x``, ``y`` (UTM m) and ``theta`` (rad); any further columns (covariance, ESS, α,
      σ², crop centre, …) are kept as extras. Plain comma-separated numbers, no quoting; blank lines
      and lines starting with ``#`` are ignored.
    * TUM: ``t x y z qx qy qz qw`` separated by whitespace, ``#`` comment lines allowed. Reading keeps
      the yaw of the quaternion as θ and ``z`` as an extra column; roll and pitch are dropped.
"""

from __future__ import annotations

import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bevpf_core.geometry.se2_np import wrap_angle, yaw_from_quaternion

CSV_REQUIRED_COLUMNS = ("t", "x", "y", "theta")
TUM_FIELDS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
TRAJECTORY_FORMATS = ("auto", "csv", "tum")
DEFAULT_MAX_DT_S = 1.0


def _first_not_increasing(t_s: np.ndarray) -> int | None:
    """Index i of the first t_s[i] <= t_s[i - 1], or None when strictly increasing."""
    bad = np.flatnonzero(np.diff(t_s) <= 0.0)
    return int(bad[0]) + 1 if bad.size else None


def _frozen_float_array(value, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    array = np.array(value, dtype=np.float64)  # a private copy, so freezing it touches no caller data
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        expected = "(T, " + ", ".join(map(str, shape_tail)) + ")" if shape_tail else "(T,)"
        raise ValueError(f"Trajectory.{name} must have shape {expected}, got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A timed sequence of SE(2) poses in UTM, with optional per-pose extra columns.

    Construction copies the inputs to read-only float64 arrays and wraps θ to [-π, π). Equality is
    identity (the fields are arrays); compare fields with numpy.

    Attributes:
        t_s: (T,) float64 timestamps in seconds, strictly increasing.
        xy: (T, 2) float64 UTM easting, northing in metres.
        theta: (T,) float64 heading in radians, counter-clockwise from east, in [-π, π).
        extras: read-only mapping from column name to a (T,) float64 array (e.g. ``z``, ``ess``,
            ``cov_xx``). Values may be NaN (not available); ``t``, ``x``, ``y``, ``theta`` are
            reserved names.

    Raises:
        ValueError: on mismatched lengths or shapes, non-finite t/x/y/θ, or timestamps that are
            not strictly increasing (naming the first offending index). Nothing is sorted or
            de-duplicated silently.
    """

    t_s: np.ndarray
    xy: np.ndarray
    theta: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t_s = _frozen_float_array(self.t_s, "t_s", ())
        xy = _frozen_float_array(self.xy, "xy", (2,))
        theta = _frozen_float_array(self.theta, "theta", ())
        n = t_s.shape[0]
        if xy.shape[0] != n or theta.shape[0] != n:
            raise ValueError(
                f"Trajectory fields differ in length: t_s {n}, xy {xy.shape[0]}, theta {theta.shape[0]}"
            )
        extras = {}
        for name, value in dict(self.extras).items():
            if not isinstance(name, str) or not name or name in CSV_REQUIRED_COLUMNS:
                raise ValueError(f"Trajectory extra column name {name!r} is empty, not a string or reserved")
            column = _frozen_float_array(value, f"extras[{name!r}]", ())
            if column.shape[0] != n:
                raise ValueError(f"Trajectory.extras[{name!r}] has {column.shape[0]} values for {n} poses")
            extras[name] = column
        for name, array in (("t_s", t_s), ("xy", xy), ("theta", theta)):
            bad = np.flatnonzero(~np.isfinite(array).all(axis=tuple(range(1, array.ndim))))
            if bad.size:
                raise ValueError(f"Trajectory.{name} is not finite at index {int(bad[0])}: {array[bad[0]].tolist()}")
        theta = wrap_angle(theta)
        theta.setflags(write=False)
        i = _first_not_increasing(t_s)
        if i is not None:
            raise ValueError(
                f"Trajectory timestamps must be strictly increasing: t_s[{i}] = {float(t_s[i])!r} s "
                f"does not follow t_s[{i - 1}] = {float(t_s[i - 1])!r} s"
            )
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "extras", types.MappingProxyType(extras))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def poses(self) -> np.ndarray:
        """(T, 3) float64 poses (x, y, θ) in UTM metres and radians (a new array)."""
        return np.concatenate([self.xy, self.theta[:, None]], axis=1)

    def select(self, index) -> Trajectory:
        """The sub-trajectory at `index` (a boolean mask of length T or increasing integer indices)."""
        return Trajectory(
            self.t_s[index], self.xy[index], self.theta[index], {k: v[index] for k, v in self.extras.items()}
        )

    def path_length_m(self) -> float:
        """Length of the polyline through the xy positions, in metres."""
        return float(np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum())


# --------------------------------------------------------------------------------------------
# Files


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of every line that is neither blank nor a # comment."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    with path.open("r", encoding="utf-8") as f:
        try:
            return [(i, s) for i, line in enumerate(f, start=1) if (s := line.strip()) and not s.startswith("#")]
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: not a text trajectory file ({exc})") from None


def _parse_table(path: Path, lines: list[tuple[int, str]], names: tuple[str, ...], sep: str | None) -> np.ndarray:
    """Parse rows of numbers into an (R, len(names)) float64 array; errors name file, line and field."""
    rows = []
    for lineno, text in lines:
        fields = text.split(sep)
        if len(fields) != len(names):
            raise ValueError(
                f"{path}:{lineno}: expected {len(names)} fields ({' '.join(names)}), found {len(fields)}"
            )
        rows.append(fields)
    try:
        return np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    except ValueError:
        pass
    table = np.empty((len(rows), len(names)), dtype=np.float64)  # slow path: say where the bad field is
    for r, ((lineno, _), fields) in enumerate(zip(lines, rows)):
        for j, (name, value) in enumerate(zip(names, fields)):
            try:
                table[r, j] = float(value)
            except ValueError:
                raise ValueError(f"{path}:{lineno}: field '{name}' is not a number: {value.strip()!r}") from None
    return table


def _check_rows(path: Path, lines: list[tuple[int, str]], table: np.ndarray, names: tuple[str, ...],
                finite: tuple[str, ...]) -> None:
    """Finite `finite` fields and strictly increasing field 't', with line numbers in the errors."""
    if table.shape[0] == 0:
        raise ValueError(f"{path}: contains no poses")
    for name in finite:
        j = names.index(name)
        bad = np.flatnonzero(~np.isfinite(table[:, j]))
        if bad.size:
            raise ValueError(f"{path}:{lines[bad[0]][0]}: field '{name}' is not finite: {float(table[bad[0], j])}")
    t_s = table[:, names.index("t")]
    i = _first_not_increasing(t_s)
    if i is not None:
        raise ValueError(
            f"{path}:{lines[i][0]}: timestamp t = {float(t_s[i])!r} s does not follow t = {float(t_s[i - 1])!r} s "
            f"(line {lines[i - 1][0]}); timestamps must be strictly increasing (sort and de-duplicate the file)"
        )


def read_csv(path: str | Path) -> Trajectory:
    """Read a trajectory from our CSV format (see the module docstring).

    Args:
        path: the CSV file.

    Returns:
        The trajectory; columns beyond ``t, x, y, theta`` become `extras` in file order.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a missing, empty or duplicate column name, a row with the wrong number of
            fields, a non-numeric field, a non-finite t/x/y/theta, non-increasing timestamps or no
            rows — the message names the file, line and field.
    """
    path = Path(path)
    lines = _data_lines(path)
    if not lines:
        raise ValueError(f"{path}: empty file, expected a header row with columns {', '.join(CSV_REQUIRED_COLUMNS)}")
    header_line, header = lines[0]
    names = tuple(name.strip() for name in header.split(","))
    if any(not name for name in names):
        raise ValueError(f"{path}:{header_line}: empty column name in header {header!r}")
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"{path}:{header_line}: duplicate column(s) {', '.join(duplicates)} in header")
    missing = [name for name in CSV_REQUIRED_COLUMNS if name not in names]
    if missing:
        raise ValueError(
            f"{path}:{header_line}: missing required column(s) {', '.join(missing)} "
            f"(header has {', '.join(names)}; required: {', '.join(CSV_REQUIRED_COLUMNS)})"
        )
    body = lines[1:]
    table = _parse_table(path, body, names, ",")
    _check_rows(path, body, table, names, finite=CSV_REQUIRED_COLUMNS)
    column = {name: table[:, j] for j, name in enumerate(names)}
    return Trajectory(
        t_s=column["t"],
        xy=np.stack([column["x"], column["y"]], axis=1),
        theta=column["theta"],
        extras={name: column[name] for name in names if name not in CSV_REQUIRED_COLUMNS},
    )


def write_csv(path: str | Path, traj: Trajectory) -> None:
    """Write `traj` in our CSV format: header ``t,x,y,theta,<extras…>``, floats that read back exactly.

    Args:
        path: the file to create or overwrite (its folder must exist).
        traj: the trajectory; its extras are written as further columns in their order.
    """
    names = [*CSV_REQUIRED_COLUMNS, *traj.extras]
    table = np.column_stack([traj.t_s, traj.xy, traj.theta, *traj.extras.values()]).reshape(len(traj), len(names))
    with Path(path).open("w", encoding="utf-8") as f:
        f.write(",".join(names) + "\n")
        for row in table.tolist():  # Python floats: repr is the shortest string that round-trips
            f.write(",".join(map(repr, row)) + "\n")


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``t x y z qx qy qz qw`` per line, ``#`` comments allowed).

    θ is the yaw of each quaternion (ZYX convention); ``z`` is kept as ``extras["z"]``; roll and
    pitch are dropped. x, y must already be UTM metres for the result to be a map-frame trajectory.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line without exactly 8 fields, a non-numeric or non-finite field, a zero
            quaternion, non-increasing timestamps or no poses — naming the file, line and field.
    """
    path = Path(path)
    lines = _data_lines(path)
    table = _parse_table(path, lines, TUM_FIELDS, None)
    _check_rows(path, lines, table, TUM_FIELDS, finite=TUM_FIELDS)
    quat = table[:, 4:8]
    tiny = np.flatnonzero(np.linalg.norm(quat, axis=1) < 1e-9)
    if tiny.size:
        raise ValueError(f"{path}:{lines[tiny[0]][0]}: quaternion (qx, qy, qz, qw) is zero")
    return Trajectory(
        t_s=table[:, 0],
        xy=table[:, 1:3],
        theta=yaw_from_quaternion(quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]),
        extras={"z": table[:, 3]},
    )


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write `traj` as TUM: ``t x y z qx qy qz qw`` with z from ``extras["z"]`` (0 without it).

    The quaternion is the pure yaw rotation (0, 0, sin(θ/2), cos(θ/2)); other extras are not
    written (TUM has no place for them). Floats are written so that they read back exactly.
    """
    z = traj.extras.get("z", np.zeros(len(traj)))
    half = 0.5 * traj.theta
    table = np.column_stack([traj.t_s, traj.xy, z, np.zeros((len(traj), 2)), np.sin(half), np.cos(half)])
    with Path(path).open("w", encoding="utf-8") as f:
        f.write("# " + " ".join(TUM_FIELDS) + "\n")
        for row in table.reshape(len(traj), 8).tolist():
            f.write(" ".join(map(repr, row)) + "\n")


def detect_format(path: str | Path) -> str:
    """'csv' or 'tum' from the file's extension (.csv, .tum), else from its first data line.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the format cannot be told.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".tum":
        return "tum"
    lines = _data_lines(path)
    if lines:
        first = lines[0][1]
        if "," in first:
            return "csv"
        if len(first.split()) == len(TUM_FIELDS):
            return "tum"
    raise ValueError(
        f"{path}: cannot tell the trajectory format (neither a CSV header with "
        f"{', '.join(CSV_REQUIRED_COLUMNS)} nor 8-field TUM lines); name the format explicitly"
    )


def read_trajectory(path: str | Path, fmt: str = "auto") -> Trajectory:
    """Read a trajectory file in `fmt` ('csv', 'tum', or 'auto' = `detect_format`)."""
    if fmt not in TRAJECTORY_FORMATS:
        raise ValueError(f"unknown trajectory format {fmt!r}; expected one of {', '.join(TRAJECTORY_FORMATS)}")
    if fmt == "auto":
        fmt = detect_format(path)
    return read_csv(path) if fmt == "csv" else read_tum(path)


# --------------------------------------------------------------------------------------------
# Interpolation and association


def interpolate(traj: Trajectory, t_s: np.ndarray) -> Trajectory:
    """Poses of `traj` at the stamps `t_s`: linear in x, y (and extras), shortest arc in θ.

    Stamps equal to one of `traj.t_s` return that pose exactly.

    Args:
        traj: a trajectory with at least two poses (or one, if every stamp equals it).
        t_s: (M,) float64 strictly increasing stamps within [traj.t_s[0], traj.t_s[-1]].

    Returns:
        A trajectory of M poses at `t_s`.

    Raises:
        ValueError: a stamp outside the trajectory's time span.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    knots = traj.t_s
    outside = (t_s < knots[0]) | (t_s > knots[-1]) if knots.size else np.ones(t_s.shape, bool)
    if outside.any():
        span = f"[{float(knots[0])!r}, {float(knots[-1])!r}] s" if knots.size else "(empty trajectory)"
        first = float(t_s[outside][0])
        raise ValueError(f"cannot interpolate at t = {first!r} s, outside the trajectory's span {span}")
    if len(traj) == 1:
        return traj.select(np.zeros(t_s.shape, dtype=np.int64))
    # Segment [i0, i0 + 1] holds each stamp; frac in [0, 1] is the position within it.
    i0 = np.clip(np.searchsorted(knots, t_s, side="right") - 1, 0, len(traj) - 2)
    i1 = i0 + 1
    frac = (t_s - knots[i0]) / (knots[i1] - knots[i0])
    xy = traj.xy[i0] + frac[:, None] * (traj.xy[i1] - traj.xy[i0])
    theta = traj.theta[i0] + frac * wrap_angle(traj.theta[i1] - traj.theta[i0])
    extras = {k: v[i0] + frac * (v[i1] - v[i0]) for k, v in traj.extras.items()}
    at_end = frac == 1.0  # the last knot: take it as is rather than a + (b - a)
    xy[at_end] = traj.xy[i1[at_end]]
    theta[at_end] = traj.theta[i1[at_end]]
    for k, v in extras.items():
        v[at_end] = traj.extras[k][i1[at_end]]
    return Trajectory(t_s, xy, theta, extras)


@dataclass(frozen=True, eq=False)
class Association:
    """Estimate poses paired with ground truth interpolated at their stamps.

    Attributes:
        est: the M estimate poses kept, in order.
        gt: ground truth at `est.t_s` (M poses, see `interpolate`).
        est_indices: (M,) int64 indices of the kept poses in the original estimate.
        n_outside: estimate poses dropped because they lie outside the ground truth's time span.
        n_in_gaps: estimate poses dropped because the ground-truth interval around them is longer
            than `max_dt_s`.
        max_dt_s: the gap limit used.
    """

    est: Trajectory
    gt: Trajectory
    est_indices: np.ndarray
    n_outside: int
    n_in_gaps: int
    max_dt_s: float

    @property
    def n_dropped(self) -> int:
        return self.n_outside + self.n_in_gaps


def associate(est: Trajectory, gt: Trajectory, *, max_dt_s: float = DEFAULT_MAX_DT_S) -> Association:
    """Pair each estimate pose with the ground truth interpolated at its timestamp.

    An estimate stamp is dropped when it lies outside [gt.t_s[0], gt.t_s[-1]], or when it falls
    strictly between two ground-truth stamps more than `max_dt_s` apart (interpolating across a
    gap in the ground truth would invent it). A stamp equal to a ground-truth stamp is always kept.

    Args:
        est: the estimated trajectory.
        gt: the ground-truth trajectory (same clock as `est`).
        max_dt_s: the longest ground-truth interval to interpolate across, seconds (> 0; may be inf).

    Returns:
        The `Association`, with counts of the dropped poses.
    """
    if not max_dt_s > 0.0:
        raise ValueError(f"max_dt_s must be > 0 seconds, got {max_dt_s}")
    t = est.t_s
    knots = gt.t_s
    if len(gt) == 0:
        keep = np.zeros(t.shape, dtype=bool)
        outside = ~keep
        in_gap = keep
    else:
        outside = (t < knots[0]) | (t > knots[-1])
        hi = np.clip(np.searchsorted(knots, t, side="left"), 0, len(gt) - 1)  # first knot >= t
        exact = knots[hi] == t
        gap = knots[hi] - knots[np.maximum(hi - 1, 0)]
        in_gap = ~outside & ~exact & (gap > max_dt_s)
        keep = ~outside & ~in_gap
    est_indices = np.flatnonzero(keep)
    est_indices.setflags(write=False)
    kept = est.select(est_indices)
    return Association(
        est=kept,
        gt=interpolate(gt, kept.t_s),
        est_indices=est_indices,
        n_outside=int(outside.sum()),
        n_in_gaps=int(in_gap.sum()),
        max_dt_s=float(max_dt_s),
    )
