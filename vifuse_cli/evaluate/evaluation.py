"""Per-window evaluation: solutions rows + mocap body tracks -> one row of errors per window and method.

Works on in-memory tables (pandas), no file I/O: :mod:`vifuse_cli.evaluate.stage` reads the dataset
and writes the results. Truth comes from :mod:`vifuse_cli.evaluate.truth`, errors from
:mod:`vifuse_cli.evaluate.metrics`.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from vifuse_cli.evaluate import metrics
from vifuse_cli.evaluate.truth import (
    NS,
    BodyTrack,
    TruthAt,
    TruthConfig,
    coop_truth,
    local_polynomials,
    single_truth,
    truth_at,
)
from vifuse_cli.geometry import matrix_to_quat, quat_to_matrix, roll_pitch_from_gravity

Array = NDArray[np.float64]
TruthAtFn = Callable[[Array], TruthAt]
EXCITATION_RATE_HZ = 25.0
LANDMARK_ID = re.compile(r"^(?:landmark:)?(\d+)$")

def status_code(status: object) -> str:
    """The code of a ``code: detail`` status (solutions, windows and evaluation statuses): the part
    before the first ':', stripped; ``''`` for a missing status."""
    return str(status).split(":", 1)[0].strip() if isinstance(status, str) else ""


# Solution statuses whose estimate is evaluated. ``model_error`` (closed forms only): the residual is above
# the noise but within what the method's own approximation predicts (tag midpoint, antiparallel pair rays,
# preintegration taken as exact) -- the estimate is the method's answer, not a failure; with real lever arms
# it is the usual status of ``linear``/``separated``, and leaving it out would evaluate almost none of them.
EVALUATED_STATUSES = ("ok", "model_error")

COOP_ERRORS = ("scale_pct", "position_m", "position_pct", "speed_pct", "velocity_mps", "rotation_deg")
SINGLE_ERRORS = ("speed_pct", "velocity_mps", "roll_deg", "pitch_deg", "gravity_deg", "distance_pct")
ERRORS = {"coop": COOP_ERRORS, "single": SINGLE_ERRORS}


@dataclass
class EvaluationInputs:
    """Everything the per-window evaluation needs (already read from the dataset)."""

    solutions: pd.DataFrame
    tracks: dict[str, BodyTrack]
    agent_order: list[str]
    gravity: float = 9.81
    landmarks_w: Array | None = None
    windows: pd.DataFrame | None = None
    config: TruthConfig = field(default_factory=TruthConfig)
    excitation: tuple[Array, dict[str, Array]] | None = None  # excitation_grid(tracks, config), if computed
    agent_truth: dict[str, TruthAt] = field(default_factory=dict)  # filled by evaluate_windows: truth at the t_refs


def acceleration_curve(track: BodyTrack, times_s: Array, half_width: float) -> Array:
    """Inertial acceleration a_W (n, 3) at ``times_s`` from local quadratic fits; NaN where too few samples."""
    out = np.full((len(times_s), 3), np.nan)
    if len(track) < 4:
        return out
    times_s = np.asarray(times_s, dtype=float)
    inside = np.flatnonzero((times_s >= track.times[0]) & (times_s <= track.times[-1]))
    coeffs, _, _ = local_polynomials(track.times, track.position, times_s[inside], half_width, 2)  # all at once
    out[inside] = 2.0 * coeffs[:, 2] / half_width**2  # NaN where local_polynomial gives None
    return out


def excitation_grid(tracks: dict[str, BodyTrack], config: TruthConfig,
                    rate_hz: float = EXCITATION_RATE_HZ) -> tuple[Array, dict[str, Array]]:
    """Regular time grid over all mocap and each agent's acceleration a_W on it (for window RMS and plots)."""
    spans = [(tr.times[0], tr.times[-1]) for tr in tracks.values() if len(tr) >= 2]
    if not spans:
        return np.zeros(0), {}
    t0, t1 = min(s[0] for s in spans), max(s[1] for s in spans)
    grid = np.arange(t0, t1 + 0.5 / rate_hz, 1.0 / rate_hz)
    return grid, {name: acceleration_curve(tr, grid, config.accel_half_width) for name, tr in tracks.items()}


def _resolve_agent(name: object, agent_order: list[str], role: int) -> str | None:
    """Solutions name agents directly; 'B1'/'B2' are read as the rig's first/second agent."""
    if name is None or (isinstance(name, float) and np.isnan(name)):
        return agent_order[role] if len(agent_order) > role else None
    s = str(name)
    if s in agent_order:
        return s
    if s in ("B1", "B2") and len(agent_order) > int(s[1]) - 1:
        return agent_order[int(s[1]) - 1]
    return s


def _vec(df: pd.DataFrame, cols: list[str]) -> Array:
    out = np.full((len(df), len(cols)), np.nan)
    for j, c in enumerate(cols):
        if c in df.columns:
            out[:, j] = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    return out


def _agent_truth(tracks: dict[str, BodyTrack], agent: str | None, t_s: Array, config: TruthConfig):
    if agent is None or agent not in tracks:
        m = len(t_s)
        reason = f"no motion capture for agent {agent}" if agent else "no agent named in the solution"
        return TruthAt(t_s, np.full((m, 3), np.nan), np.full((m, 3), np.nan), np.full((m, 3), np.nan),
                       np.full((m, 3, 3), np.nan), [reason] * m)
    return truth_at(tracks[agent], t_s, config)


def _window_rms(grid: Array, magnitude: Array, t_start: Array, t_end: Array) -> Array:
    out = np.full(len(t_start), np.nan)
    if grid.size == 0:
        return out
    for i, (a, b) in enumerate(zip(t_start, t_end, strict=True)):
        if not (np.isfinite(a) and np.isfinite(b)):
            continue
        lo, hi = np.searchsorted(grid, a, "left"), np.searchsorted(grid, b, "right")
        seg = magnitude[lo:hi]
        seg = seg[np.isfinite(seg)]
        if seg.size:
            out[i] = float(np.sqrt(np.mean(seg * seg)))
    return out


#: Feature estimates beyond this (m, per coordinate) are left unassigned (-1) rather than matched.
MAX_FEATURE_COORDINATE_M = 1e6


def nearest_landmarks(estimates: Array, truth: Array) -> NDArray[np.int64]:
    """The true landmark each estimated feature points at: least angle between directions from B's origin.

    ``estimates`` (K, 3), ``truth`` (L, 3), both in B; returns the landmark index per feature, -1 for
    non-finite, zero or diverged (beyond ``MAX_FEATURE_COORDINATE_M``) estimates. By direction, not by
    Euclidean distance, so a feature at the wrong scale keeps its landmark (its distance error stays
    visible instead of being flattered by a nearer landmark); many-to-one, because the detector may split
    one landmark into several tracks within a window (a one-to-one assignment pushed the second track onto
    another landmark and reported 70-370 % errors for a correct estimate).
    """
    out = np.full(estimates.shape[0], -1, dtype=np.int64)
    bounded = np.isfinite(estimates) & (np.abs(estimates) < MAX_FEATURE_COORDINATE_M)
    norm = np.linalg.norm(np.where(bounded, estimates, 0.0), axis=1)  # (no overflow on diverged ones)
    usable = np.all(bounded, axis=1) & (norm > 1e-9)
    truth_norm = np.linalg.norm(truth, axis=1)
    if truth.shape[0] == 0 or not usable.any() or not (truth_norm > 0).any():
        return out
    est_dir = estimates[usable] / norm[usable, None]
    truth_dir = np.where(truth_norm[:, None] > 0, truth / np.maximum(truth_norm, 1e-300)[:, None], np.nan)
    cosines = np.nan_to_num(est_dir @ truth_dir.T, nan=-np.inf)
    out[np.flatnonzero(usable)] = np.argmax(cosines, axis=1)
    return out


def feature_mapping(samples: list[tuple[list[str], Array, Array]]) -> tuple[dict[str, int], str]:
    """Which rig landmark each feature id is, from every window where it was estimated.

    ``samples``: (feature ids, estimates (K, 3), true landmark positions (L, 3)) per window. The
    detector names features ``landmark:<track id>`` (track ids count up in order of discovery, they are
    not rig indices), an external bearings CSV may use rig indices. So each window votes with the
    landmark each feature points at (:func:`nearest_landmarks`) and each id takes its majority landmark: one fixed mapping for the
    whole dataset, so a bad estimate in one window is not re-assigned to flatter it. Returns the
    mapping and ``'id'`` when it is the identity on ``landmark:<k>`` / ``<k>`` ids, else ``'track-vote'``.
    """
    votes: dict[str, dict[int, int]] = {}
    for ids, est, truth in samples:
        for fid, lm in zip(ids, nearest_landmarks(est, truth), strict=True):
            if lm >= 0:
                votes.setdefault(fid, {}).setdefault(int(lm), 0)
                votes[fid][int(lm)] += 1
    mapping = {fid: max(v, key=lambda lm: (v[lm], -lm)) for fid, v in votes.items()}
    parsed = {fid: LANDMARK_ID.match(fid) for fid in mapping}
    identity = bool(mapping) and all(m is not None and int(m.group(1)) == mapping[f] for f, m in parsed.items())
    return mapping, "id" if identity else "track-vote"


_NOT_DIAGNOSTICS = ("imu1_", "imu2_", "gravity", "clock_offset_", "cam1_", "cam2_")


def _window_columns(windows: pd.DataFrame | None) -> tuple[pd.DataFrame | None, list[str], list[str]]:
    """windows.parquet reduced to one row per join key: times, status, numeric diagnostics.

    windows.parquet has one row per window and ordered pair (coop) or agent (single); its ``mode``
    column is the solutions' ``solver``. The join keys are ``window_id`` plus whichever of
    solver / observer / target the table has.
    """
    if windows is None or "window_id" not in windows.columns or windows.empty:
        return None, [], []
    w = windows.rename(columns={"mode": "solver"}) if "mode" in windows.columns else windows.copy()
    keys = ["window_id"] + [k for k in ("solver", "observer", "target") if k in w.columns]
    for k in keys[1:]:
        w[k] = w[k].astype(object).where(w[k].notna(), "").astype(str)
    w = w.drop_duplicates(keys, keep="first")
    known = {"t_start_ns", "t_end_ns", "t_ref_ns", "status", "status_detail", *keys}
    diag = [c for c in w.columns if c not in known and not c.startswith(_NOT_DIAGNOSTICS)
            and pd.api.types.is_numeric_dtype(w[c])]
    return w, keys, diag


def evaluate_windows(inputs: EvaluationInputs) -> pd.DataFrame:
    """One row per solutions row: status, reason, errors, truth, excitation, diagnostics."""
    sol = inputs.solutions.reset_index(drop=True)
    cfg = inputs.config
    n = len(sol)
    wins, win_keys, diag_cols = _window_columns(inputs.windows)
    t_ref_ns = sol["t_ref_ns"].to_numpy(dtype=np.int64)
    out = pd.DataFrame({
        "window_id": sol["window_id"].to_numpy(dtype=np.int64),
        "solver": sol["solver"].astype(str).to_numpy(),
        "method": sol["method"].astype(str).to_numpy(),
        "t_ref_ns": t_ref_ns,
        "solution_status": sol["status"].astype(str).to_numpy(),
    })
    observers = [_resolve_agent(o, inputs.agent_order, 0) for o in sol["observer"]]
    targets = [(_resolve_agent(t, inputs.agent_order, 1) if s == "coop" else None)
               for t, s in zip(sol.get("target", pd.Series([None] * n)), out["solver"], strict=True)]
    out["observer"] = observers
    out["target"] = targets
    t_start = np.full(n, np.nan)
    t_end = np.full(n, np.nan)
    out["t_start_ns"] = pd.array([pd.NA] * n, dtype="Int64")
    out["t_end_ns"] = pd.array([pd.NA] * n, dtype="Int64")
    out["window_status"] = pd.array([None] * n, dtype=object)
    if wins is not None:
        left = pd.DataFrame({"window_id": out["window_id"], "solver": out["solver"],
                             "observer": [o or "" for o in observers], "target": [t or "" for t in targets]})
        joined = left[win_keys].merge(wins, on=win_keys, how="left")
        assert len(joined) == n
        for c in ("t_start_ns", "t_end_ns"):
            if c in joined.columns:
                out[c] = pd.array(joined[c].to_numpy(), dtype="Int64")
        t_start = out["t_start_ns"].astype("Float64").to_numpy(dtype=float, na_value=np.nan) * NS
        t_end = out["t_end_ns"].astype("Float64").to_numpy(dtype=float, na_value=np.nan) * NS
        if "status" in joined.columns:
            detail = joined["status_detail"] if "status_detail" in joined.columns else pd.Series([None] * n)
            out["window_status"] = [None if not isinstance(st, str) else
                                    (f"{st}: {d}" if isinstance(d, str) and d and ":" not in st else st)
                                    for st, d in zip(joined["status"], detail, strict=True)]
        for c in diag_cols:
            out[f"window_{c}"] = pd.to_numeric(joined[c], errors="coerce").to_numpy(dtype=float)

    # truth per agent, once for every time it is needed
    truth_rows: dict[str, dict] = {}
    needed: dict[str, list[int]] = {}
    for i in range(n):
        for a in (observers[i], targets[i]):
            if a is not None:
                needed.setdefault(a, []).append(i)
    for a, idx in needed.items():
        rows_a = np.unique(np.asarray(idx))
        times, inverse = np.unique(t_ref_ns[rows_a], return_inverse=True)  # each method shares the window's t_ref
        truth = _agent_truth(inputs.tracks, a, times.astype(float) * NS, cfg)
        truth_rows[a] = {"index": {int(k): int(j) for k, j in zip(rows_a, inverse, strict=True)}, "truth": truth}
        inputs.agent_truth[a] = truth

    grid, grid_acc = inputs.excitation if inputs.excitation is not None else excitation_grid(inputs.tracks, cfg)

    errors = {k: np.full(n, np.nan) for k in dict.fromkeys(COOP_ERRORS + SINGLE_ERRORS)}
    truth_cols = {k: np.full(n, np.nan) for k in
                  [f"true_p{a}" for a in "xyz"] + [f"true_v{a}" for a in "xyz"] + [f"true_q{a}" for a in "xyzw"]
                  + [f"true_g{a}" for a in "xyz"] + ["true_roll", "true_pitch", "true_distance_m", "true_speed_mps",
                                                     "accel_mps2", "accel_rms_mps2", "truth_position_sigma_m",
                                                     "truth_rotation_sigma_deg"]}
    has_truth = np.zeros(n, dtype=bool)
    solved = np.zeros(n, dtype=bool)
    reason: list[str | None] = [None] * n
    per_feature: list[list[float] | None] = [None] * n
    feature_ids: list[list[str] | None] = [None] * n
    feature_lms: list[list[int] | None] = [None] * n
    feature_match: list[str | None] = [None] * n
    status_ok = np.array([status_code(s) in EVALUATED_STATUSES for s in out["solution_status"]], dtype=bool)

    def take(agent: str | None, rows: NDArray[np.int64]) -> TruthAt:
        info = truth_rows[agent]
        j = np.array([info["index"][int(r)] for r in rows], dtype=np.int64)
        tr = info["truth"]
        return TruthAt(tr.times[j], tr.position[j], tr.velocity[j], tr.acceleration[j], tr.rotation[j],
                       [tr.reasons[k] for k in j],
                       None if tr.rotation_sigma is None else tr.rotation_sigma[j],
                       None if tr.rotation_window is None else tr.rotation_window[j],
                       None if tr.position_sigma is None else tr.position_sigma[j])

    est_p = _vec(sol, ["px", "py", "pz"])
    est_v = _vec(sol, ["vx", "vy", "vz"])
    est_q = _vec(sol, ["qx", "qy", "qz", "qw"])
    est_g = _vec(sol, ["gx", "gy", "gz"])
    est_rp = _vec(sol, ["roll", "pitch"])

    # cooperative rows, grouped by ordered pair
    coop = np.flatnonzero(out["solver"].to_numpy() == "coop")
    pairs: dict[tuple, list[int]] = {}
    for i in coop:
        pairs.setdefault((observers[i], targets[i]), []).append(int(i))
    for (obs, tgt), rows_list in pairs.items():
        rows = np.asarray(rows_list, dtype=np.int64)
        if obs is None or tgt is None:
            for i in rows:
                reason[i] = "coop solution without observer/target agents"
            continue
        t1, t2 = take(obs, rows), take(tgt, rows)
        p, v, r, a = coop_truth(t1, t2)
        for k, i in enumerate(rows):
            rs = [x for x in (t1.reasons[k], t2.reasons[k]) if x]
            if rs:
                reason[i] = "; ".join(rs)
            else:
                has_truth[i] = True
        q_true = np.full((len(rows), 4), np.nan)
        ok_r = np.all(np.isfinite(r), axis=(1, 2))
        if ok_r.any():
            q_true[ok_r] = matrix_to_quat(r[ok_r])
        r_est = np.full((len(rows), 3, 3), np.nan)
        fin_q = np.all(np.isfinite(est_q[rows]), axis=1) & (np.linalg.norm(np.nan_to_num(est_q[rows]), axis=1) > 0)
        if fin_q.any():
            r_est[fin_q] = quat_to_matrix(est_q[rows][fin_q])
        finite = np.all(np.isfinite(est_p[rows]), axis=1) & np.all(np.isfinite(est_v[rows]), axis=1) & fin_q
        solved[rows] = status_ok[rows] & finite
        errors["scale_pct"][rows] = metrics.scale_error_pct(est_p[rows], p)
        errors["position_m"][rows] = metrics.position_error_m(est_p[rows], p)
        errors["position_pct"][rows] = metrics.position_error_pct(est_p[rows], p)
        errors["speed_pct"][rows] = metrics.speed_error_pct(est_v[rows], v)
        errors["velocity_mps"][rows] = metrics.velocity_error_mps(est_v[rows], v)
        errors["rotation_deg"][rows] = metrics.rotation_error(r_est, r)
        for j, ax in enumerate("xyz"):
            truth_cols[f"true_p{ax}"][rows] = p[:, j]
            truth_cols[f"true_v{ax}"][rows] = v[:, j]
        for j, ax in enumerate("xyzw"):
            truth_cols[f"true_q{ax}"][rows] = q_true[:, j]
        truth_cols["true_distance_m"][rows] = np.linalg.norm(p, axis=1)
        truth_cols["true_speed_mps"][rows] = np.linalg.norm(v, axis=1)
        truth_cols["accel_mps2"][rows] = np.linalg.norm(a, axis=1)
        if t1.rotation_sigma is not None and t2.rotation_sigma is not None:
            arc = np.linalg.norm(p, axis=1) * t1.rotation_sigma
            s1 = t1.position_sigma if t1.position_sigma is not None else np.zeros(len(rows))
            s2 = t2.position_sigma if t2.position_sigma is not None else np.zeros(len(rows))
            truth_cols["truth_position_sigma_m"][rows] = np.sqrt(arc**2 + s1**2 + s2**2)
            truth_cols["truth_rotation_sigma_deg"][rows] = np.degrees(np.hypot(t1.rotation_sigma, t2.rotation_sigma))
        if grid.size and obs in grid_acc and tgt in grid_acc:
            mag = np.linalg.norm(grid_acc[tgt] - grid_acc[obs], axis=1)
            truth_cols["accel_rms_mps2"][rows] = _window_rms(grid, mag, t_start[rows], t_end[rows])

    # single-agent rows, grouped by agent
    single = np.flatnonzero(out["solver"].to_numpy() == "single")
    agents: dict[str | None, list[int]] = {}
    for i in single:
        agents.setdefault(observers[i], []).append(int(i))
    lm = inputs.landmarks_w
    for agent, rows_list in agents.items():
        rows = np.asarray(rows_list, dtype=np.int64)
        if agent is None:
            for i in rows:
                reason[i] = "single solution without an agent"
            continue
        st = take(agent, rows)
        tr = single_truth(st, inputs.gravity, lm)
        for k, i in enumerate(rows):
            if st.reasons[k]:
                reason[i] = st.reasons[k]
            else:
                has_truth[i] = True
        g_est = est_g[rows]
        roll_est, pitch_est = est_rp[rows, 0].copy(), est_rp[rows, 1].copy()
        fill = ~np.isfinite(roll_est) | ~np.isfinite(pitch_est)
        if fill.any():
            with np.errstate(invalid="ignore", divide="ignore"):
                r_from_g, p_from_g = roll_pitch_from_gravity(g_est[fill])
            roll_est[fill], pitch_est[fill] = r_from_g, p_from_g
        finite = np.all(np.isfinite(est_v[rows]), axis=1) & np.all(np.isfinite(g_est), axis=1)
        solved[rows] = status_ok[rows] & finite
        errors["speed_pct"][rows] = metrics.speed_error_pct(est_v[rows], tr.velocity)
        errors["velocity_mps"][rows] = metrics.velocity_error_mps(est_v[rows], tr.velocity)
        errors["roll_deg"][rows] = metrics.angle_difference_deg(roll_est, tr.roll)
        errors["pitch_deg"][rows] = metrics.angle_difference_deg(pitch_est, tr.pitch)
        errors["gravity_deg"][rows] = metrics.direction_error_deg(g_est, tr.gravity)
        for j, ax in enumerate("xyz"):
            truth_cols[f"true_v{ax}"][rows] = tr.velocity[:, j]
            truth_cols[f"true_g{ax}"][rows] = tr.gravity[:, j]
        truth_cols["true_roll"][rows] = tr.roll
        truth_cols["true_pitch"][rows] = tr.pitch
        truth_cols["true_speed_mps"][rows] = np.linalg.norm(tr.velocity, axis=1)
        truth_cols["accel_mps2"][rows] = np.linalg.norm(st.acceleration, axis=1)
        if st.rotation_sigma is not None:
            truth_cols["truth_rotation_sigma_deg"][rows] = np.degrees(st.rotation_sigma)
        if grid.size and agent in grid_acc:
            truth_cols["accel_rms_mps2"][rows] = _window_rms(grid, np.linalg.norm(grid_acc[agent], axis=1),
                                                             t_start[rows], t_end[rows])
        parsed: list[tuple[int, int, list[str], Array]] = []
        for k, i in enumerate(rows):
            ids = sol.at[i, "feature_ids"] if "feature_ids" in sol.columns else None
            xyz = sol.at[i, "features_xyz"] if "features_xyz" in sol.columns else None
            if ids is None or xyz is None or len(ids) == 0:
                continue
            ids = [str(x) for x in ids]
            est_f = np.asarray(list(xyz), dtype=float).reshape(-1, 3)
            feature_ids[i] = ids
            if est_f.shape[0] != len(ids):
                feature_match[i] = f"bad features_xyz length {est_f.size} for {len(ids)} ids"
            elif tr.features is None:
                feature_match[i] = "rig has no landmarks"
                feature_lms[i] = [-1] * len(ids)
            else:
                parsed.append((k, int(i), ids, est_f))
        voters = [(ids, est_f, tr.features[k]) for k, i, ids, est_f in parsed if has_truth[i] and solved[i]]
        mapping, how = feature_mapping(voters) if voters else ({}, "id")
        for k, i, ids, est_f in parsed:
            idx = np.array([mapping.get(fid, -1) for fid in ids], dtype=np.int64)
            feature_match[i] = how
            feature_lms[i] = idx.tolist()
            d = np.full(len(ids), np.nan)
            ok = idx >= 0
            d[ok] = metrics.scale_error_pct(est_f[ok], tr.features[k][idx[ok]])
            per_feature[i] = d.tolist()
            if np.isfinite(d).any():
                errors["distance_pct"][i] = float(np.nanmean(d))

    code = np.where(~has_truth, "no_truth", np.where(solved, "ok", "unsolved"))
    status: list[str] = []
    for i in range(n):
        if code[i] == "unsolved":
            reason[i] = (out.at[i, "solution_status"] if not status_ok[i] else "non-finite estimate")
        elif code[i] == "ok":
            reason[i] = None
        elif not reason[i]:
            reason[i] = "no truth"
        status.append("ok" if code[i] == "ok" else f"{code[i]}: {reason[i]}")  # 'code: detail', like the solvers
    out["status"] = status
    out["reason"] = reason
    out["solved"] = solved
    out["has_truth"] = has_truth
    keep = code == "ok"
    for k, v in errors.items():
        out[k] = np.where(keep, v, np.nan)  # errors only where both truth and an accepted solution exist
    out["distance_pct_per_feature"] = [pf if keep[i] else None for i, pf in enumerate(per_feature)]
    out["feature_ids"] = feature_ids
    out["feature_landmarks"] = feature_lms
    out["feature_match"] = feature_match
    for k, v in truth_cols.items():
        out[k] = v
    for j, ax in enumerate("xyz"):  # the estimates themselves (for TUM files and plots; not in the schema)
        out[f"est_p{ax}"] = est_p[:, j]
    for j, ax in enumerate("xyzw"):
        out[f"est_q{ax}"] = est_q[:, j]
    for c in ("residual_rms_rad", "condition_number", "runtime_us"):
        out[c] = pd.to_numeric(sol[c], errors="coerce").to_numpy(dtype=float) if c in sol.columns else np.nan
    out["n_candidates"] = (pd.array(sol["n_candidates"], dtype="Int32") if "n_candidates" in sol.columns
                           else pd.array([pd.NA] * n, dtype="Int32"))
    return out.sort_values(["solver", "method", "window_id", "observer"], kind="stable").reset_index(drop=True)


def truth_check(table: pd.DataFrame, simulator: dict[str, TruthAtFn], gravity: float) -> dict:
    """Compare the mocap-derived truth of every row with the simulator's exact truth.

    ``simulator`` maps agent -> function(t_query_s) -> TruthAt (see :func:`truth.sampled_truth_at`).
    Returns the number of rows compared and the median and largest deviations (``<key>_median``,
    ``<key>_max``): position (coop P) in mm, velocity (coop V and single V) in cm/s, rotation (coop R)
    and gravity direction (single chi) in deg.
    """
    rows = table[table["has_truth"]]
    pos_err: list[float] = []
    vel_err: list[float] = []
    rot_err: list[float] = []
    grav_err: list[float] = []
    compared = 0
    for (solver, obs, tgt), sub in rows.groupby(["solver", "observer", rows["target"].fillna("")], sort=False):
        t = sub["t_ref_ns"].to_numpy(dtype=float) * NS
        if obs not in simulator or (solver == "coop" and tgt not in simulator):
            continue
        a = simulator[obs](t)
        v_true = sub[["true_vx", "true_vy", "true_vz"]].to_numpy(dtype=float)
        if solver == "coop":
            b = simulator[tgt](t)
            p, v, r, _ = coop_truth(a, b)
            pos_err += list(np.linalg.norm(p - sub[["true_px", "true_py", "true_pz"]].to_numpy(dtype=float), axis=1))
            q = sub[["true_qx", "true_qy", "true_qz", "true_qw"]].to_numpy(dtype=float)
            rot_err += list(metrics.rotation_error(quat_to_matrix(q), r))
        else:
            st = single_truth(a, gravity)
            v = st.velocity
            grav_err += list(metrics.direction_error_deg(sub[["true_gx", "true_gy", "true_gz"]].to_numpy(dtype=float),
                                                         st.gravity))
        vel_err += list(np.linalg.norm(v - v_true, axis=1))
        compared += len(sub)

    def stat(values: list[float], scale: float, how: Callable[[Array], float]) -> float | None:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        return float(how(v) * scale) if v.size else None

    out: dict = {"rows": compared}
    for key, values, scale in (("position_mm", pos_err, 1e3), ("velocity_cms", vel_err, 1e2),
                               ("rotation_deg", rot_err, 1.0), ("gravity_deg", grav_err, 1.0)):
        out[f"{key}_median"] = stat(values, scale, np.median)
        out[f"{key}_max"] = stat(values, scale, np.max)
    return out
