"""Batch studies (issue 10): the pure parts of ``pendulum-mhe study``.

``study --preset paper --vary noise_mm=0.1,0.3 rate_hz=60,100 --seeds 5`` simulates, for every
combination of the varied settings and every seed, a rig (calibration trials and a held-out log),
identifies it, estimates theta on the log and scores it against the truth. Here:
:func:`parse_vary` (the ``--vary`` items, keys :data:`VARY_KEYS`), :func:`study_rigs` (the product
of the values times the seeds, validated), :func:`simulate_study_rig` (a rig's files and its
``study.toml``, the held-out trials as logs), :func:`truth_angle` (a log's truth in the estimates'
convention) and :func:`plot_planning` (theta RMSE against each setting).

Seed ``s`` of every combination draws its noise and gaps from ``SynthOptions.seed = s``: the
combinations are compared on the same random numbers (a paired design).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from pendulum_rig import PARAMETER_NAMES, PRESETS, DataError, PhysicalParameters
from pendulum_rig.atomic import make_dirs, save_png, write_text_atomic
from pendulum_rig.manifest import Known, manifest_text
from pendulum_rig.params import PARAMETER_RANGES, check_parameter_value
from pendulum_rig.synth import FORMATS, SynthOptions, manifest_name, simulate_rig

__all__ = ["STUDY_MANIFEST", "VARY_KEYS", "StudyRig", "parse_vary", "plot_planning", "simulate_study_rig",
           "study_rigs", "truth_angle"]

#: The manifest :func:`simulate_study_rig` writes beside ``rig.toml`` (written last: a complete rig).
STUDY_MANIFEST = "study.toml"


class VaryKey(NamedTuple):
    """What a ``--vary`` key changes: ``group`` (where it goes), ``type`` (int or float), ``meaning``."""

    group: str
    type: type
    meaning: str


#: The settings a study can vary, ``key -> VaryKey(group, type, meaning)``. Groups: ``"nondimensional"``, a
#: field of :class:`~pendulum_rig.NondimensionalParameters`, the preset's others held, converted back with
#: the preset's ``It``, ``Ic``, ``k2 / k``, ``b`` and share of ``M Rc^2`` in ``It - m L^2 - Ic`` (``Rc`` is
#: the preset's unless ``M Rc`` or ``m L^2`` changes; the split never fails; no split changes the motion);
#: ``g`` is the set's ``omega_s^2 beta L / alpha``, the preset's unless alpha, beta, omega_s or L varies.
#: ``"options"``: a field of :class:`~pendulum_rig.SynthOptions`; ``"gap"``: one end of its ``gap_s``;
#: ``"geometry"``: a field of its ``geometry``; ``"log"``: the held-out trials' (in_manifest=False) duration.
VARY_KEYS: dict[str, VaryKey] = {
    **{n: VaryKey("nondimensional", float, PARAMETER_RANGES[n][3]) for n in PARAMETER_NAMES},
    "rate_hz": VaryKey("options", float, "marker frame rate, Hz"),
    "noise_mm": VaryKey("options", float, "marker noise std per coordinate, mm"),
    "gaps_per_marker": VaryKey("options", int, "dropout gaps per marker per trial"),
    "gap_min_s": VaryKey("gap", float, "shortest dropout gap, s"),
    "gap_max_s": VaryKey("gap", float, "longest dropout gap, s"),
    "encoder_ratio": VaryKey("options", int, "encoder samples per marker frame"),
    "encoder_counts": VaryKey("options", int, "encoder counts per revolution (0: exact)"),
    "encoder_sign": VaryKey("options", int, "encoder direction, 1 or -1"),
    "encoder_offset_rad": VaryKey("options", float, "encoder zero offset, rad"),
    "slider_lateral_mm": VaryKey("geometry", float, "slider marker offset along e_perp, mm"),
    "slider_out_of_plane_mm": VaryKey("geometry", float, "slider marker offset out of plane, mm"),
    "pendulum_along_mm": VaryKey("geometry", float, "pendulum marker distance along the rod, mm"),
    "pendulum_out_of_plane_mm": VaryKey("geometry", float, "pendulum marker offset out of plane, mm"),
    "yaw_rad": VaryKey("geometry", float, "azimuth of the swing plane, rad"),
    "log_duration_s": VaryKey("log", float, "duration of the held-out log, s"),
}


@dataclass(frozen=True)
class StudyRig:
    """One rig of a study: a combination of the varied settings and a seed.

    Parameters
    ----------
    name : str
        Unique, filesystem-safe, the rig's folder name: ``noise_mm=0.3_rate_hz=100_seed=2``.
    params : PhysicalParameters
        The truth.
    options : SynthOptions
        How it is recorded (its ``seed`` is `seed`).
    settings : dict
        Varied key -> value (float; int for the int settings), in the ``--vary`` order.
    seed : int
    preset : str or None
        The preset of the parameters (recorded in ``truth.json``).
    """

    name: str
    params: PhysicalParameters
    options: SynthOptions
    settings: dict = field(hash=False)
    seed: int = 0
    preset: str | None = None


def _fmt(value: float) -> str:
    """A value in a rig's name: shortest round-trip form, ``100`` for ``100.0``, no ``+``."""
    if isinstance(value, int) or (value.is_integer() and abs(value) < 1e15):
        return str(int(value))
    return repr(float(value)).replace("+", "")


def _coerce(key: str, value, item: str) -> int | float:
    """One value of `key` (a string from the command line or a number), as its setting's type."""
    kind = VARY_KEYS[key].type
    bad = DataError(None, "--vary", f"{'an integer' if kind is int else 'a finite number'} for each value of {key}",
                    f"{value!r} in {item!r}")
    if isinstance(value, bool) or not isinstance(value, (str, int, float, np.integer, np.floating)):
        raise bad
    try:
        v = float(value.strip()) if isinstance(value, str) else float(value)
    except ValueError:
        raise bad from None
    if not math.isfinite(v) or (kind is int and not v.is_integer()):
        raise bad
    return int(v) if kind is int else v


def _values(key: str, values: Sequence, item: str) -> tuple:
    if key not in VARY_KEYS:
        raise DataError(None, "--vary", "a key among " + ", ".join(VARY_KEYS), f"unknown key {key!r} in {item!r}")
    out = tuple(_coerce(key, v, item) for v in values)
    if not out:
        raise DataError(None, "--vary", f"one or more values of {key} (KEY=V1,V2,...)", f"none in {item!r}")
    if len(set(out)) != len(out):
        raise DataError(None, "--vary", f"distinct values of {key}", f"a repeated value in {item!r}")
    return out


def parse_vary(items: Iterable[str]) -> dict[str, tuple]:
    """The ``--vary`` items of the command line: ``KEY=V1,V2,...`` each.

    Parameters
    ----------
    items : iterable of str
        E.g. ``["noise_mm=0.1,0.3,1.0", "rate_hz=60,100,200"]``. Keys are :data:`VARY_KEYS`.

    Returns
    -------
    dict of str to tuple
        Key -> values in the order given, floats (ints for the int settings of :data:`VARY_KEYS`):
        ``{"noise_mm": (0.1, 0.3, 1.0), "rate_hz": (60.0, 100.0, 200.0)}``.

    Raises
    ------
    DataError
        Naming ``--vary`` and the item: an unknown key (listing the valid ones), a key twice, no
        value, a value not a finite number (an integer for the int settings), a value twice.
    """
    items = [items] if isinstance(items, str) else items
    out: dict[str, tuple] = {}
    for item in items:
        key, sep, text = item.partition("=") if isinstance(item, str) else ("", "", "")
        key = key.strip()
        if not sep or not key:
            raise DataError(None, "--vary", "KEY=V1,V2,... (e.g. noise_mm=0.1,0.3)", repr(item))
        if key in out:
            raise DataError(None, "--vary", "each key once", f"{key!r} again in {item!r}")
        out[key] = _values(key, text.split(",") if text.strip() else [], item)
    return out


def _physical(params0: PhysicalParameters, changes: dict) -> PhysicalParameters:
    """`params0` with some nondimensional groups changed, the others held (see :data:`VARY_KEYS`)."""
    for k, v in changes.items():
        check_parameter_value(k, v, field=k)
    nd = params0.to_nondimensional().replace(**changes)
    It, Ic = params0.It, params0.Ic
    m = nd.alpha * It / nd.L**2
    m_Rc = m * nd.L / nd.beta - m * nd.L                   # M Rc, fixed by the groups
    rigid = It - m * nd.L**2 - Ic                          # Jc + M Rc^2: the pendulum about its pivot
    share = params0.M * params0.Rc**2 / (It - params0.m * params0.L**2 - Ic)
    if not rigid > 0:
        raise DataError(None, "alpha", "m L^2 below It - Ic (alpha < 1 - Ic / It)", f"{nd.alpha:g}")
    params = nd.to_physical(m=m, Rc=share * rigid / m_Rc, Ic=Ic, k2_fraction=params0.k2 / params0.k, b=params0.b)
    check_parameter_value("g", params.g, field="g = omega_s^2 beta L / alpha")
    return params


def _build(params0: PhysicalParameters, base: SynthOptions, settings: dict) -> tuple[PhysicalParameters, SynthOptions]:
    """The parameters and options of one combination; a DataError names the combination."""
    by = {g: {k: v for k, v in settings.items() if VARY_KEYS[k].group == g}
          for g in ("nondimensional", "options", "gap", "geometry", "log")}
    try:
        params = _physical(params0, by["nondimensional"]) if by["nondimensional"] else params0
        changes = dict(by["options"])
        if by["gap"]:
            lo, hi = base.gap_s
            changes["gap_s"] = (float(by["gap"].get("gap_min_s", lo)), float(by["gap"].get("gap_max_s", hi)))
        if by["geometry"]:
            changes["geometry"] = dataclasses.replace(base.geometry, **by["geometry"])
        if by["log"]:
            if all(t.in_manifest for t in base.trials):
                raise DataError(None, "log_duration_s", "a held-out trial (in_manifest=False)", "none")
            d = by["log"]["log_duration_s"]
            changes["trials"] = tuple(t if t.in_manifest else dataclasses.replace(t, duration_s=d) for t in base.trials)
        options = dataclasses.replace(base, **changes)
    except DataError as exc:
        expected = exc.expected if exc.field in settings else f"{exc.field}: {exc.expected}"
        label = "--vary " + " ".join(f"{k}={_fmt(v)}" for k, v in settings.items())
        raise DataError(None, label, expected, exc.found) from None
    return params, options


def study_rigs(preset: str | PhysicalParameters, vary: Mapping[str, Sequence], seeds: int, *,
               base: SynthOptions | None = None) -> list[StudyRig]:
    """Every rig of a study: each combination of the varied values, each seed.

    Parameters
    ----------
    preset : str or PhysicalParameters
        A key of :data:`pendulum_rig.PRESETS` (``"paper"``), or the parameters themselves.
    vary : mapping of str to sequence of numbers
        Key -> values (:func:`parse_vary`; keys :data:`VARY_KEYS`). Empty: one combination.
    seeds : int
        Seeds per combination, ``0 .. seeds - 1``, >= 1.
    base : SynthOptions, optional, keyword-only
        The recording the settings change; default ``SynthOptions(formats=("c3d",))``.

    Returns
    -------
    list of StudyRig
        ``prod(len(values)) * seeds`` rigs, the first key varying slowest, the seed fastest.

    Raises
    ------
    DataError
        An unknown preset or key, ``seeds < 1``, a value the dataclasses refuse (``noise_mm=-1``):
        naming ``--vary KEY=VALUE`` (or the combination: ``gap_min_s`` above ``gap_max_s``).
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise DataError(None, "--preset", "one of " + ", ".join(PRESETS), repr(preset))
        params0, preset_name = PRESETS[preset](), preset
    elif isinstance(preset, PhysicalParameters):
        params0, preset_name = preset, None
    else:
        raise DataError(None, "preset", "a preset name or PhysicalParameters", type(preset).__name__)
    if isinstance(seeds, bool) or not isinstance(seeds, (int, np.integer)) or seeds < 1:
        raise DataError(None, "--seeds", "a positive number of seeds", repr(seeds))
    base = SynthOptions(formats=("c3d",)) if base is None else base
    if not isinstance(base, SynthOptions):
        raise DataError(None, "base", "SynthOptions", type(base).__name__)
    if not isinstance(vary, Mapping):
        raise DataError(None, "--vary", "a mapping of key -> values", type(vary).__name__)
    vary = {k: tuple(v) if isinstance(v, Iterable) and not isinstance(v, str) else (v,) for k, v in vary.items()}
    vary = {k: _values(k, v, f"{k}={','.join(map(str, v))}") for k, v in vary.items()}
    for key, values in vary.items():                     # each value alone: errors name KEY=VALUE
        for v in values:
            _build(params0, base, {key: v})
    rigs = []
    for combo in itertools.product(*vary.values()):
        settings = dict(zip(vary, combo, strict=True))
        params, options = _build(params0, base, settings)
        for seed in range(int(seeds)):
            name = "_".join([*(f"{k}={_fmt(v)}" for k, v in settings.items()), f"seed={seed}"])
            rigs.append(StudyRig(name=name, params=params, options=dataclasses.replace(options, seed=seed),
                                 settings=dict(settings), seed=seed, preset=preset_name))
    return rigs


def simulate_study_rig(rig: StudyRig, folder: str | Path, *, command: str | None = None,
                       progress=None) -> Path:
    """Simulate one study rig into `folder` and write its manifest ``study.toml``.

    ``study.toml`` lists the calibration trials as ``rig.toml`` does (the same markers,
    reference channel and known ``g``) and every held-out trial of a kind with a pendulum
    angle (locked, coupled) as a ``log``, in ``rig.toml``'s format. It is written last,
    atomically: a folder without it is an interrupted rig.

    Parameters
    ----------
    rig : StudyRig
    folder : str or Path
        The rig's folder (created; reused if it exists).
    command : str, optional, keyword-only
        The command line, recorded in ``truth.json``.
    progress : callable, optional, keyword-only
        ``progress(message)``, one line per trial.

    Returns
    -------
    Path
        ``folder / "study.toml"``.
    """
    if not isinstance(rig, StudyRig):
        raise DataError(None, "rig", "a StudyRig", type(rig).__name__)
    out = Path(folder)
    synth = simulate_rig(rig.params, out, options=rig.options, preset=rig.preset, command=command,
                         progress=progress)
    formats = rig.options.formats
    fmt = next(f for f in FORMATS if f in formats and manifest_name(f, formats) == "rig.toml")
    doc = tomllib.loads(synth.manifest.read_text())
    markers, reference = doc["markers"], doc.get("reference", {})
    known = {k: Known(v["value"], v.get("std")) if isinstance(v, dict) else float(v)
             for k, v in doc.get("known", {}).items()}
    trials = [(t["file"], t["kind"]) for t in doc["trial"]]
    trials += [(f"{t.name}.{fmt}", "log") for t in rig.options.trials if not t.in_manifest and t.kind != "slider"]
    text = manifest_text(name=rig.name, pendulum_marker=markers.get("pendulum"), slider_marker=markers["slider"],
                         encoder_channel=reference.get("channel"), encoder_unit=reference.get("unit", "rad"),
                         csv_length_unit=doc.get("csv", {}).get("length_unit"), known=known, trials=trials)
    return write_text_atomic(out / STUDY_MANIFEST, text)


def truth_angle(folder: str | Path, log: str) -> tuple[np.ndarray, np.ndarray]:
    """The true theta of a simulated log, in the estimates' (the encoder's) convention.

    Parameters
    ----------
    folder : str or Path
        The rig's folder (``truth.json``, ``truth/<log>_states.csv.gz``).
    log : str
        The log's stem (``"coupled_holdout"``; a file name such as ``coupled_holdout.c3d`` works too).

    Returns
    -------
    time_s : ndarray, shape (T,)
        Frame times, s.
    theta_rad : ndarray, shape (T,)
        ``encoder_sign * theta + encoder_offset_rad``, rad (``truth.json``'s ``encoder`` entry).

    Raises
    ------
    DataError
        Naming the file: ``truth.json`` or the states missing or unreadable, no encoder entry,
        a log without a pendulum angle (a slider trial).
    """
    folder, stem = Path(folder), Path(str(log)).name
    stem = Path(stem).stem if Path(stem).suffix.lstrip(".").lower() in FORMATS else stem
    truth_path = folder / "truth.json"
    if not truth_path.is_file():
        raise DataError(truth_path, "file", "the truth.json of a simulated rig", "no such file")
    try:
        truth = json.loads(truth_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(truth_path, "file", "valid JSON", str(exc).splitlines()[0]) from None
    enc = truth.get("encoder") if isinstance(truth, dict) else None
    sign, offset = (enc.get("sign"), enc.get("offset_rad")) if isinstance(enc, dict) else (None, None)
    if (sign not in (1, -1) or isinstance(offset, bool) or not isinstance(offset, (int, float))
            or not math.isfinite(offset)):
        raise DataError(truth_path, "encoder", "{sign: 1 | -1, offset_rad: a finite number}", repr(enc))
    states_path = folder / "truth" / f"{stem}_states.csv.gz"
    if not states_path.is_file():
        raise DataError(states_path, "file", f"the true states of log {stem!r}", "no such file")
    try:
        states = pd.read_csv(states_path)
    except (OSError, EOFError, ValueError) as exc:
        raise DataError(states_path, "file", "a gzip-compressed CSV of states", str(exc).splitlines()[0]) from None
    for col in ("time_s", "theta_rad"):
        if col not in states.columns:
            raise DataError(states_path, col, "a column of the true states (a locked or coupled trial)", "missing")
    return (states["time_s"].to_numpy(dtype=float),
            sign * states["theta_rad"].to_numpy(dtype=float) + float(offset))


def plot_planning(table: pd.DataFrame, settings: Iterable[str], folder: str | Path, *,
                  band: tuple[float, float] = (10.0, 90.0), dpi: int = 110) -> list[Path]:
    """The planning charts: theta RMSE against each varied setting, one line per method.

    Each point is the median of ``theta_rmse_deg`` over the seeds and the other settings at that
    value, the band the `band` percentiles, of the rows with a ``log``, status ``"ok"`` and a
    positive RMSE (the others are counted in the title). Log y; log x when the values span > 10x.

    Parameters
    ----------
    table : pandas.DataFrame
        A study's results table: ``log``, ``method``, ``status``, ``theta_rmse_deg``, the settings.
    settings : iterable of str
        The varied settings (a ``vary`` mapping works: its keys).
    folder : str or Path
        Where the PNGs go (created).
    band : (float, float), keyword-only
        Percentiles of the band, in [0, 100]; ``(0, 100)`` is min-max.
    dpi : int, keyword-only

    Returns
    -------
    list of Path
        ``<folder>/rmse_vs_<setting>.png`` per setting, written atomically.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    if not isinstance(table, pd.DataFrame):
        raise DataError(None, "table", "a pandas DataFrame (the results table)", type(table).__name__)
    names = [settings] if isinstance(settings, str) else list(settings)
    for col in ("log", "method", "status", "theta_rmse_deg", *names):
        if col not in table.columns:
            raise DataError(None, col, "a column of the results table", "missing")
    lo_q, hi_q = (float(b) for b in band)
    if not 0.0 <= lo_q <= hi_q <= 100.0:
        raise DataError(None, "band", "percentiles 0 <= low <= high <= 100", repr(band))
    folder = make_dirs(folder)
    est = table[table["log"].fillna("").astype(str) != ""]
    rmse = pd.to_numeric(est["theta_rmse_deg"], errors="coerce")
    ok = (est["status"] == "ok") & np.isfinite(rmse) & (rmse > 0)
    good = est[ok].assign(theta_rmse_deg=rmse[ok])
    methods = sorted(est["method"].astype(str).unique())  # the same colour per method on every chart
    left_out = int((~ok).sum())
    band_words = "min-max" if (lo_q, hi_q) == (0.0, 100.0) else f"{lo_q:g}-{hi_q:g} %"
    paths = []
    for name in names:
        fig = Figure(figsize=(7.0, 4.5), layout="constrained")
        ax = FigureCanvasAgg(fig).figure.add_subplot()
        xs = np.sort(pd.to_numeric(est[name], errors="coerce").dropna().unique())
        for i, method in enumerate(methods):
            rows = good[good["method"].astype(str) == method]
            rows = rows.assign(**{name: pd.to_numeric(rows[name], errors="coerce")}).dropna(subset=[name])
            if rows.empty:
                continue
            g = rows.groupby(name)["theta_rmse_deg"]
            x, med = g.median().index.to_numpy(dtype=float), g.median().to_numpy()
            lo, hi = g.quantile(lo_q / 100).to_numpy(), g.quantile(hi_q / 100).to_numpy()
            colour = f"C{i % 10}"
            ax.plot(x, med, marker="o", color=colour, label=method)
            if x.size > 1:
                ax.fill_between(x, lo, hi, color=colour, alpha=0.2, lw=0)
            ax.vlines(x, lo, hi, color=colour, alpha=0.6, lw=1.5)
        if ax.lines:
            ax.set_yscale("log")
            ax.legend(title="method", fontsize="small")
        else:
            ax.text(0.5, 0.5, "no successful estimate", transform=ax.transAxes, ha="center", va="center")
        if xs.size > 1 and xs[0] > 0 and xs[-1] / xs[0] > 10:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
        if 0 < xs.size <= 12:
            ax.set_xticks(xs, [_fmt(float(v)) for v in xs])
        meaning = VARY_KEYS[name].meaning if name in VARY_KEYS else ""
        ax.set_xlabel(f"{name} ({meaning})" if meaning else name)
        ax.set_ylabel("theta RMSE [deg]")
        ax.set_title(f"theta RMSE vs {name}: median over seeds and other settings, band {band_words}"
                     + (f"\n{left_out} of {len(est)} estimates failed or unscored (not shown)" if left_out else ""),
                     fontsize="medium")
        ax.grid(True, which="both", alpha=0.3)
        path = folder / f"rmse_vs_{name}.png"
        save_png(fig, path, dpi=dpi, layout=False)
        paths.append(path)
    return paths
