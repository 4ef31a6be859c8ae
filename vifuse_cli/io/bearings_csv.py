"""External bearings: a CSV ``t_ns,observer,target,bx,by,bz,sigma_rad`` from another detector.

Each row is a unit vector in the observer's body frame B pointing at the target agent's body origin
(or at ``landmark:<id>``). Rows go straight to the ``bearings`` table with ``camera='external'``,
``mode='external'``, ``status='ok'``, so ``window`` can use them instead of ``detect``'s.
Vectors are renormalized when their norm is off by more than 1e-9 (counted as repaired); rows with
non-finite values, a zero vector or a non-positive sigma are left out and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from vifuse_cli.errors import RecordingError
from vifuse_cli.io.asl import csv_error_message

COLUMNS = ["t_ns", "observer", "target", "bx", "by", "bz", "sigma_rad"]
NORM_TOL = 1e-9


@dataclass
class BearingsResult:
    table: pa.Table
    rows_in: int
    left_out: dict[str, int] = field(default_factory=dict)
    repaired: dict[str, int] = field(default_factory=dict)


def read_bearings_csv(path: Path, agents: list[str]) -> BearingsResult:
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8-sig", newline="") as fh:
            header = [c.strip() for c in fh.readline().strip().split(",")]
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read bearings CSV ({exc.strerror or exc})") from exc
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise RecordingError(
            f"{path}: line 1: bearings CSV needs the columns {','.join(COLUMNS)}; "
            f"missing {', '.join(missing)}"
        )
    types = {
        "t_ns": pa.int64(),
        "observer": pa.string(),
        "target": pa.string(),
        **{c: pa.float64() for c in ("bx", "by", "bz", "sigma_rad")},
    }
    try:
        tbl = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(skip_rows=1, column_names=header),
            convert_options=pacsv.ConvertOptions(
                column_types=types, include_columns=COLUMNS, strings_can_be_null=False
            ),
        )
    except pa.ArrowInvalid as exc:
        raise RecordingError(csv_error_message(path, header, str(exc))) from exc
    n = tbl.num_rows
    obs = np.asarray(tbl.column("observer").to_pylist(), dtype=object)
    tgt = np.asarray(tbl.column("target").to_pylist(), dtype=object)
    obs = np.array([str(o).strip() for o in obs], dtype=object)
    tgt = np.array([str(t).strip() for t in tgt], dtype=object)
    known = set(agents)
    for i in range(n):
        if obs[i] not in known:
            raise RecordingError(
                f"{path}: line {i + 2}: observer {obs[i]!r} is not an agent of the rig ({', '.join(agents)})"
            )
        t = tgt[i]
        if t not in known and not (t.startswith("landmark:") and len(t) > len("landmark:")):
            raise RecordingError(
                f"{path}: line {i + 2}: target {t!r} is neither an agent of the rig "
                f"({', '.join(agents)}) nor 'landmark:<id>'"
            )
        if t == obs[i]:
            raise RecordingError(f"{path}: line {i + 2}: observer and target are both {t!r}")
    if tbl.column("t_ns").null_count:
        raise RecordingError(f"{path}: empty t_ns cells")
    t_ns = tbl.column("t_ns").to_numpy(zero_copy_only=False).astype(np.int64)
    b = np.column_stack([tbl.column(c).to_numpy(zero_copy_only=False) for c in ("bx", "by", "bz")]).astype(
        float
    )
    sigma = tbl.column("sigma_rad").to_numpy(zero_copy_only=False).astype(float)
    left: dict[str, int] = {}
    repaired: dict[str, int] = {}
    finite = np.isfinite(b).all(axis=1) & np.isfinite(sigma)
    norm = np.linalg.norm(np.where(finite[:, None], b, 0.0), axis=1)
    zero = finite & (norm == 0)
    bad_sigma = finite & ~zero & (sigma <= 0)
    keep = finite & ~zero & ~bad_sigma
    for reason, mask in (("nan_or_inf", ~finite), ("zero_vector", zero), ("nonpositive_sigma", bad_sigma)):
        if mask.any():
            left[reason] = int(mask.sum())
    off = keep & (np.abs(norm - 1.0) > NORM_TOL)
    if off.any():
        repaired["renormalized"] = int(off.sum())
        b[off] /= norm[off, None]
    t_ns, obs, tgt, b, sigma = t_ns[keep], obs[keep], tgt[keep], b[keep], sigma[keep]
    # sort (observer, t_ns, target), stable; exact duplicates of the key are left out (first kept)
    order = np.lexsort((tgt.astype(str), t_ns, obs.astype(str)))
    t_ns, obs, tgt, b, sigma = t_ns[order], obs[order], tgt[order], b[order], sigma[order]
    if len(t_ns) > 1:
        dup = np.zeros(len(t_ns), bool)
        dup[1:] = (t_ns[1:] == t_ns[:-1]) & (obs[1:] == obs[:-1]) & (tgt[1:] == tgt[:-1])
        if dup.any():
            left["duplicate_timestamp"] = int(dup.sum())
            k = ~dup
            t_ns, obs, tgt, b, sigma = t_ns[k], obs[k], tgt[k], b[k], sigma[k]
    m = len(t_ns)
    empty = pa.array([[]] * m, type=pa.list_(pa.float64()))
    table = pa.table(
        {
            "observer": pa.array(obs.tolist(), pa.string()),
            "camera": pa.array(["external"] * m, pa.string()),
            "t_ns": pa.array(t_ns, pa.int64()),
            "t_cam_ns": pa.nulls(m, pa.int64()),
            "target": pa.array(tgt.tolist(), pa.string()),
            "status": pa.array(["ok"] * m, pa.string()),
            "mode": pa.array(["external"] * m, pa.string()),
            "n_tags": pa.array(np.zeros(m, np.int32)),
            "tag_u": empty,
            "tag_v": empty,
            "tag_bx": empty,
            "tag_by": empty,
            "tag_bz": empty,
            "bx": pa.array(b[:, 0]),
            "by": pa.array(b[:, 1]),
            "bz": pa.array(b[:, 2]),
            "sigma_rad": pa.array(sigma),
        }
    )
    return BearingsResult(table, n, left, repaired)
