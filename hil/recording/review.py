"""Review a recorded run: read the .rrd back, align the streams, compute the metrics.

The recording is read with Rerun's catalog/dataframe API (a local server on
127.0.0.1 with the file as dataset ``runs``).  The plant's samples (true ΔT,
delivered heat) define the time base; controller quantities (references, gains)
are piecewise constant between control cycles and are carried onto it by
zero-order hold (before the controller's first sample: its first value).

Any controller: a recording without the built-in controller's telemetry (another
program, an ECU) is reviewed from the bus and the plant alone.  The controlled window
is the plant's (its first RUNNING sample to the last HeatCmd with CtrlState RUNNING
the tap published), the references are the scenario's from the window's start, with
the SetPoints frames' override where the tap saw one, and the commanded heat is the
plant's applied command.  The controller's timing on the wire is the tap's ``wire``
stream (:func:`hil.analysis.wire.wire_timing`); the built-in controller's own timing,
where it is there too, is shown beside it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hil.analysis.metrics import METRIC_KEYS, compute_metrics
from hil.errors import HilError

if TYPE_CHECKING:
    from hil.config.schema import Scenario

SIM_TIME = "sim_time"
PLANT = "/plant/state/"
CONTROLLER = "/controller/state/"
#: The references the metrics use when the recording has no controller telemetry (the
#: scenario's, or the SetPoints override): not entities of the recording.
REFERENCE = "/reference/"
BUS = "/bus/"
WIRE = "/bus/wire/"
TIMING = "/controller/timing/"
PLANT_FIELDS = ("dT1", "dT2", "Tf1", "Tf2", "Tf1_cmd", "Tf2_cmd", "mode")
BUS_FIELDS = ("HeatCmd/CtrlState", "SetPoints/Override", "SetPoints/dT1_ref", "SetPoints/dT2_ref")
WIRE_FIELDS = (
    "period_s",
    "commands",
    "skipped",
    "stale_commands",
    "interval_p50_s",
    *(f"{n}_{q}_s" for n in ("jitter", "latency") for q in ("p50", "p99", "max")),
)
TIMING_FIELDS = (
    *(f"{n}_{q}" for n in ("latency", "lateness", "compute") for q in ("p50", "p99", "max")),
    "overruns",
    "cycles",
)
CONTROLLER_FIELDS = (
    "ref1",
    "ref2",
    "k1",
    "k2",
    "k1_min",
    "k1_max",
    "k10",
    "k20",
    "Tf1_cmd",
    "Tf2_cmd",
    "s1",
    "s2",
    "sigma",
    "state",
)
RUNNING = 1  # controller/state/state (and HeatCmd's CtrlState) while controlling
PLANT_RUNNING = 1  # plant/state/mode: PlantMode.RUNNING
OVERRIDE = 1  # SetPoints/Override: Override.OVERRIDE
REQUIRED = (
    PLANT + "dT1",
    PLANT + "dT2",
    PLANT + "Tf1",
    PLANT + "Tf2",
)
CONTROLLER_REFS = (CONTROLLER + "ref1", CONTROLLER + "ref2")

Series = tuple[np.ndarray, np.ndarray]  # (sim time s, value)


@dataclass(frozen=True)
class Traces:
    """Signals on the plant's time base ``t``, keyed by entity path."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    samples: dict[str, int]
    #: "controller" (its telemetry's references) or "scenario" (the bus and the plant)
    references: str = "controller"
    #: last values of the tap's ``wire`` stream and of the controller's ``timing``
    wire: dict[str, float] | None = None
    controller_timing: dict[str, float] | None = None

    def get(self, path: str) -> np.ndarray | None:
        return self.signals.get(path)


def read_scalars(path: Path, entities: Iterable[str]) -> dict[str, Series]:
    """(time, value) of each scalar entity present in the recording at ``path``."""
    import pyarrow.compute as pc
    import rerun as rr

    path = Path(path)
    if not path.is_file():
        raise HilError(f"{path}: no such recording")
    wanted = list(entities)
    out: dict[str, Series] = {}
    try:
        with rr.server.Server(
            host="127.0.0.1", port=0, datasets={"runs": [str(path.resolve())]}
        ) as server:
            dataset = server.client().get_dataset("runs")
            table = dataset.filter_contents(wanted).reader(index=SIM_TIME).to_arrow_table()
    except (OSError, ValueError, RuntimeError) as exc:
        raise HilError(f"{path}: cannot read the recording: {exc}") from exc
    if SIM_TIME not in table.column_names:
        return out
    t_all = table.column(SIM_TIME).cast("int64").to_numpy(zero_copy_only=False) * 1e-9
    for entity in wanted:
        name = f"{entity}:Scalars:scalars"
        if name not in table.column_names:
            continue
        col = table.column(name)
        valid = col.is_valid().to_numpy(zero_copy_only=False)
        values = pc.list_element(col.filter(col.is_valid()), 0)
        v = values.to_numpy(zero_copy_only=False).astype(float)
        t = t_all[valid]
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out


def hold(series: Series, t: np.ndarray) -> np.ndarray:
    """Zero-order hold of ``series`` onto times ``t`` (first value before its start)."""
    ts, vs = series
    idx = np.searchsorted(ts, t, side="right") - 1
    return vs[np.clip(idx, 0, len(vs) - 1)]


def _last(data: dict[str, Series], prefix: str, fields: Iterable[str]) -> dict[str, float] | None:
    out = {f: float(data[prefix + f][1][-1]) for f in fields if prefix + f in data}
    return out or None


def load_traces(path: Path, scenario: Scenario | None = None) -> Traces:
    """Plant and controller signals of a recording on the plant's time base; without
    the built-in controller's telemetry, from the bus and the plant and the references
    of ``scenario`` (required then: the recording does not name it)."""
    entities = [
        *(PLANT + f for f in PLANT_FIELDS),
        *(CONTROLLER + f for f in CONTROLLER_FIELDS),
        *(BUS + f for f in BUS_FIELDS),
        *(WIRE + f for f in WIRE_FIELDS),
        *(TIMING + f for f in TIMING_FIELDS),
    ]
    data = read_scalars(path, entities)
    missing = [e for e in REQUIRED if e not in data or data[e][0].size == 0]
    if missing:
        raise HilError(f"{path}: recording has no samples of {', '.join(missing)}")
    wire = _last(data, WIRE, WIRE_FIELDS)
    timing = _last(data, TIMING, TIMING_FIELDS)
    t = data[PLANT + "dT1"][0]
    if all(e in data and data[e][0].size for e in CONTROLLER_REFS):
        # The metrics cover the controlled window only: from the controller's first
        # RUNNING cycle to its last sample (before it, the plant holds under local
        # control; after it, the stopped controller's safe command cools the kilns).
        state = data.get(CONTROLLER + "state")
        if state is not None and np.any(state[1] == RUNNING):
            ts, vs = state
            t_lo, t_hi = float(ts[vs == RUNNING][0]), float(ts[-1])
            keep = (t >= t_lo) & (t <= t_hi)
            if np.count_nonzero(keep) >= 2:
                t = t[keep]
        signals = {e: hold(s, t) for e, s in data.items()}
        samples = {e: int(s[0].size) for e, s in data.items()}
        return Traces(t, signals, samples, wire=wire, controller_timing=timing)
    if scenario is None:
        raise HilError(
            f"{path}: no built-in controller telemetry ({CONTROLLER}ref1): reviewing from "
            "the bus and the plant needs the scenario's references: give --scenario "
            "NAME_OR_PATH"
        )
    t, refs = _plant_window(data, t, scenario)
    signals = {e: hold(s, t) for e, s in data.items()}
    signals.update(refs)
    samples = {e: int(s[0].size) for e, s in data.items()}
    return Traces(t, signals, samples, "scenario", wire, timing)


def _plant_window(
    data: dict[str, Series], t: np.ndarray, sc: Scenario
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The controlled window from the plant and the bus, and the references on it."""
    from hil.analysis.build import References

    mode = data.get(PLANT + "mode")
    if mode is None or not np.any(mode[1] == PLANT_RUNNING):
        raise HilError(
            "the plant never ran under a controller (no plant/state/mode RUNNING): "
            "nothing to review"
        )
    t_lo = float(mode[0][mode[1] == PLANT_RUNNING][0])
    cmd = data.get(BUS + "HeatCmd/CtrlState")
    if cmd is not None and np.any((cmd[1] == RUNNING) & (cmd[0] >= t_lo)):
        t_hi = float(cmd[0][cmd[1] == RUNNING][-1])
    else:
        t_hi = float(mode[0][mode[1] == PLANT_RUNNING][-1])
    t_hi = min(t_hi, t_lo + sc.duration_s)
    keep = (t >= t_lo) & (t <= t_hi)
    if np.count_nonzero(keep) >= 2:
        t = t[keep]
    ref = References.of(sc)
    tau = t - t_lo
    r = [np.array([ref.at(ch, float(x))[0] for x in tau]) for ch in (0, 1)]
    ov = data.get(BUS + "SetPoints/Override")
    if ov is not None and np.any(ov[1] == OVERRIDE):
        on = hold(ov, t) == OVERRIDE
        on &= t >= ov[0][0]
        for ch in (0, 1):
            sp = data.get(BUS + f"SetPoints/dT{ch + 1}_ref")
            if sp is not None:
                r[ch] = np.where(on, hold(sp, t), r[ch])
    return t, {REFERENCE + "ref1": r[0], REFERENCE + "ref2": r[1]}


def metrics_of(traces: Traces) -> dict[str, float | bool | None]:
    """:func:`hil.analysis.metrics.compute_metrics` on aligned traces."""
    s = traces.signals
    refs = CONTROLLER if traces.references == "controller" else REFERENCE
    return compute_metrics(
        traces.t,
        s[PLANT + "dT1"],
        s[PLANT + "dT2"],
        s[refs + "ref1"],
        s[refs + "ref2"],
        s[PLANT + "Tf1"],
        s[PLANT + "Tf2"],
    )


def review_recording(path: Path, scenario: Scenario | None = None) -> dict[str, object]:
    """Metrics (every key of METRIC_KEYS) plus ``samples`` per entity and ``duration_s``;
    ``wire`` and ``controller_timing`` where the recording has them; ``references``
    "scenario" where they came from ``scenario`` (no controller telemetry)."""
    return summarize(load_traces(path, scenario), faults=scenario.faults if scenario else ())


def summarize(traces: Traces, *, faults: Iterable[object] = ()) -> dict[str, object]:
    """The review result of loaded traces (see :func:`review_recording`), with the
    recording's verdict (:func:`hil.recording.verdict.recording_validity`)."""
    from hil.recording.verdict import recording_validity

    result: dict[str, object] = dict(metrics_of(traces))
    result["validity"] = recording_validity(traces, faults=faults)
    result["samples"] = traces.samples
    result["duration_s"] = float(traces.t[-1] - traces.t[0])
    if traces.references != "controller":
        result["references"] = traces.references
    if traces.wire is not None:
        result["wire"] = traces.wire
    if traces.controller_timing is not None:
        result["controller_timing"] = traces.controller_timing
    return result


def format_table(result: dict[str, object]) -> str:
    """A two-column text table of a review result."""

    def fmt(v: object) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return "inf" if math.isinf(v) else f"{v:.4g}"
        return str(v)

    rows = [(k, fmt(result[k])) for k in METRIC_KEYS]
    rows.append(("duration_s", fmt(result.get("duration_s"))))
    v = result.get("validity")
    if isinstance(v, dict):
        why = "; ".join(str(r) for r in v.get("reasons") or [])
        rows.append(("validity", f"{v.get('verdict')}" + (f": {why}" if why else "")))
        rows += [("not counted", str(note)) for note in v.get("not_counted") or []]
    if "references" in result:
        rows.append(("references", f"{result['references']} (no controller telemetry)"))
    rows += timing_rows(result)
    samples = result.get("samples")
    if isinstance(samples, dict):
        rows += [(f"samples {e}", str(n)) for e, n in sorted(samples.items())]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _n(d: dict[str, object], key: str) -> int:
    v = d.get(key)
    return int(v) if isinstance(v, int | float) and v == v else 0


def _us(v: object) -> str:
    return "-" if not isinstance(v, int | float) or v != v else f"{1e6 * v:.0f}"


def timing_rows(result: dict[str, object]) -> list[tuple[str, str]]:
    """Controller timing, side by side: on the wire (the tap) and as the built-in
    controller measures itself, p50/p99/max in microseconds (wall)."""
    wire = result.get("wire")
    own = result.get("controller_timing")
    w = wire if isinstance(wire, dict) else {}
    o = own if isinstance(own, dict) else {}
    if not (w or o):
        return []

    def three(d: dict[str, object], key: str) -> str:
        return "/".join(_us(d.get(key.format(q=q))) for q in ("p50", "p99", "max"))

    rows = []
    if w:
        rows.append(
            (
                "on the wire (us, p50/p99/max)",
                f"command jitter {three(w, 'jitter_{q}_s')} against {_us(w.get('period_s'))}; "
                f"sensor-to-command {three(w, 'latency_{q}_s')}; "
                f"{_n(w, 'skipped')} cycles skipped, {_n(w, 'commands')} commands",
            )
        )
    if o:
        rows.append(
            (
                "controller's own (us)",
                f"lateness {three(o, 'lateness_{q}')}; sensor-to-command "
                f"{three(o, 'latency_{q}')}; {_n(o, 'overruns')} overruns",
            )
        )
    return rows
