"""What a calibration report shows, read once from a version's files.

``report.json`` layouts differ by how a version was fitted (reference fit, mode-table refit,
Q(r) refit, later kinds): :class:`VersionContent` collects the parts the plots and tables need
and tolerates missing ones (each plot then says what is missing instead of failing).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from app.pipeline.segmenter import MODES_FILE, PROFILE_FILE, Q_FILE, REPORT_FILE


@dataclass(frozen=True)
class Score:
    """One validation row: per-class IoU (percent, None = undefined) and mIoU of a model."""

    model: str
    protocol: str
    iou: dict[str, float | None]
    miou: float | None


@dataclass
class VersionContent:
    """The parts of one profile version a report shows (plain JSON data)."""

    name: str
    version: int
    report: dict[str, Any]
    profile: dict[str, Any] = field(default_factory=dict)
    mode_table: dict[str, Any] | None = None
    q: dict[str, Any] | None = None
    plot_data: dict[str, Any] | None = None
    active: bool | None = None
    versions: list[int] = field(default_factory=list)

    @classmethod
    def from_files(
        cls,
        name: str,
        version: int,
        files: Mapping[str, bytes],
        *,
        plot_data: dict[str, Any] | None = None,
        active: bool | None = None,
        versions: list[int] | None = None,
    ) -> VersionContent:
        """Parse ``files`` (name -> bytes; ``report.json`` at least).

        ``plot_data`` (e.g. recomputed by :func:`app.reports.stats.plot_data_for_version`)
        stands in when ``report.json`` holds none.
        """
        report = _json(files.get(REPORT_FILE)) or {}
        profile = _json(files.get(PROFILE_FILE)) or {}
        modes = report.get("mode_table") if isinstance(report.get("mode_table"), dict) else None
        if modes is None:
            modes = _json(files.get(MODES_FILE))
        q = None
        rq = report.get("q")
        if isinstance(rq, dict) and "coefficients" in rq:
            q = rq
        elif Q_FILE in files:
            q = _json(files[Q_FILE])
        recorded = report.get("plots")
        pd = recorded if isinstance(recorded, dict) else plot_data
        return cls(
            name=name, version=version, report=report, profile=profile,
            mode_table=modes if isinstance(modes, dict) else None,
            q=q if isinstance(q, dict) else None, plot_data=pd,
            active=active, versions=list(versions or []),
        )

    # ------------------------------------------------------------------ derived views
    @property
    def plot_data_source(self) -> str:
        """Where the plot data came from: recorded at fit time, recomputed, or none."""
        if isinstance(self.report.get("plots"), dict):
            return "recorded in report.json at fit time"
        if self.plot_data is not None:
            return "recomputed from the fitting scans with this version's files"
        return "none"

    def scores(self) -> list[Score]:
        """Validation rows of every model in ``report["validation"]`` (every protocol)."""
        val = self.report.get("validation")
        if not isinstance(val, dict):
            return []
        entries: list[tuple[str, dict[str, Any]]] = []
        if _is_scored(val):
            entries.append((self.name, val))
        entries += [(k, v) for k, v in val.items() if isinstance(v, dict) and _is_scored(v)]
        out = []
        for model, entry in entries:
            for protocol in PROTOCOL_KEYS:
                s = entry.get(protocol)
                if isinstance(s, dict) and isinstance(s.get("iou"), dict):
                    out.append(Score(model, protocol, {str(k): _num(v) for k, v in
                                                       s["iou"].items()}, _num(s.get("miou"))))
        return out

    def confusions(self) -> dict[str, dict[str, Any]]:
        """``{model: {"names": [...], "matrix": [[...]]}}`` of the paper-protocol validation.

        From the plot data when recorded there, else from ``validation.<model>.paper_protocol
        .confusion`` (a (K, K+1) list, classes in the IoU order, last column = other).
        """
        out: dict[str, dict[str, Any]] = {}
        pd = self.plot_data or {}
        if isinstance(pd.get("confusion"), dict):
            for model, entry in pd["confusion"].items():
                if isinstance(entry, dict) and "matrix" in entry:
                    out[str(model)] = entry
        val = self.report.get("validation")
        if isinstance(val, dict):
            cands = [(self.name, val)] if _is_scored(val) else []
            cands += [(k, v) for k, v in val.items() if isinstance(v, dict) and _is_scored(v)]
            for model, entry in cands:
                pp = entry.get("paper_protocol")
                if model in out or not isinstance(pp, dict) or "confusion" not in pp:
                    continue
                conf = pp["confusion"]
                if isinstance(conf, dict) and "matrix" in conf:
                    out[model] = conf
                elif isinstance(conf, list):
                    out[model] = {"names": list(pp.get("iou", {})), "matrix": conf}
        return out


#: The protocol keys of a validation entry (``app.fitting.protocols.ProtocolScorers``), in the
#: order the report lists them.
PROTOCOL_KEYS: tuple[str, ...] = ("paper_protocol", "all_ranges", "all_labelled", "semantickitti")


def as_dict(v: Any) -> dict[str, Any]:
    """``v`` when it is a dict, else an empty one (report parts are optional)."""
    return v if isinstance(v, dict) else {}


def _is_scored(d: dict[str, Any]) -> bool:
    return any(isinstance(d.get(p), dict) and "iou" in d[p] for p in PROTOCOL_KEYS)


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


def _json(data: bytes | None) -> Any:
    if data is None:
        return None
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
