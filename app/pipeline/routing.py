"""Which profile labels a scan: chosen only when the scan's structure matches, never silently.

Without ``sensor=`` (:func:`route`) a profile is chosen only when the scan's measured structure
(:mod:`app.sensors.structure`: range-image grid and row elevations, ring elevations, or the
elevations of an unorganised cloud) matches the profile's beam layout
(:mod:`app.sensors.layout`; the shipped profiles' from :mod:`app.sensors.known`) *and* its
intensity values can be in the profile's units, and its coordinates can be metres from that
sensor (the median return within its range). Otherwise :class:`NoMatchingProfile` (422):
one short sentence (what was seen, how to register the sensor) and ``candidates``, every
profile with what it expects and the measured mismatch. A profile without a
known layout is never chosen automatically (it is listed, to be named with ``sensor=``).

With ``sensor=`` (:func:`check_explicit`) the named profile is used unless the scan clearly
contradicts it (another beam count or beam elevations, intensity outside its units, or
coordinates that are not metres from the sensor, e.g. millimetres): then
422 says what was seen and what was expected (the numbers in ``candidates``, as above).
Scans without a return are never refused (every label is 0 whatever the profile).

Either way the decision carries the range-image grid the scan was found to form, so an
ouster-sdk (beam-major) frame of a sensor whose profile was fitted on column-major RELLIS
scans still takes the range-image path.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.errors import InvalidParameter, NoMatchingProfile
from app.profiles import SensorProfile
from app.scan import Grid, IntensityEvidence, Scan, intensity_evidence
from app.sensors.known import layout_of
from app.sensors.layout import BeamLayout, Match, compare_cloud, compare_rows
from app.sensors.structure import (
    ScanStructure,
    distance_compatible,
    measure,
    units_compatible,
)

#: How to register a sensor, appended to every refusal (the details are in ``candidates``).
REGISTER_HINT = "register the sensor with POST /profiles or lidarseg profiles create"
#: What to do about coordinates that cannot be metres from the sensor (e.g. millimetres).
METRES_HINT = "send coordinates in metres in the sensor's frame"
#: Longest refusal message: one sentence a user can act on; the numbers go to ``candidates``.
MAX_MESSAGE_CHARS = 300


@dataclass(frozen=True)
class RoutingDecision:
    """Which profile a scan goes to and why (reported in the X-Routing header).

    ``grid``: the range-image layout the scan's point order forms (None: unorganised); the
    caller attaches it to the scan before segmenting. ``grid_checked``: it was found by the
    range-image check (not given with the scan). ``intensity_scale``: the scale detected
    from the routed scan's values for the chosen profile's units (None: not detected, e.g.
    the client gave one), for the segmenter to reuse on the same values.
    """

    profile: str
    reason: str
    grid: Grid | None = None
    grid_checked: bool = False
    intensity_scale: float | None = None


@dataclass(frozen=True)
class Assessment:
    """One profile against one scan."""

    name: str
    layout: BeamLayout | None
    structure: Match | None  # None: the profile has no layout to compare with
    units_ok: bool
    units_seen: str
    units: str
    #: The scale that brings the scan's values to the profile's units (None: not detected).
    intensity_scale: float | None = None
    #: Whether the coordinates can be metres from this sensor (:func:`distance_compatible`).
    distance_ok: bool = True
    distance_seen: str = ""
    max_range_m: float = 0.0

    @property
    def matches(self) -> bool:
        return (self.structure is not None and self.structure.ok is True and self.units_ok
                and self.distance_ok)

    @property
    def rank(self) -> tuple[bool, float, str]:
        """Order among the profiles a scan matches: the scan's own lidar mode first, then the
        closest beam layout, then the name (so the choice never depends on load order)."""
        assert self.structure is not None
        return (self.structure.other_mode, self.structure.error, self.name)

    @property
    def distance_problem(self) -> str:
        """Why the coordinates are not metres from this sensor, with what to do."""
        return (f"{self.distance_seen}, beyond its {self.max_range_m:g} m range: "
                f"{METRES_HINT} (millimetres / 1000)")

    def candidate(self) -> dict[str, Any]:
        """The ``candidates`` entry of a refusal."""
        expects = self.layout.describe() if self.layout is not None else "an unknown beam layout"
        why = []
        if self.structure is None:
            why.append("its beam layout is unknown, name it with sensor= to use it")
        elif self.structure.ok is not True:
            why.append(self.structure.detail)
        if not self.units_ok:
            why.append(f"{self.units_seen} is not in {self.units} units")
        if not self.distance_ok:
            why.append(self.distance_problem)
        return {"sensor": self.name, "expects": f"{expects}; intensity in {self.units} units",
                "mismatch": "; ".join(why) or None}


def compare(structure: ScanStructure, layout: BeamLayout) -> Match:
    """The scan's structure against one layout (rows, rings or cloud)."""
    if structure.grid is not None:
        assert structure.row_elevations is not None
        if structure.grid.rows != layout.beams:
            return Match(False, f"{structure.grid.rows} beams seen, {layout.beams} expected")
        if layout.columns and layout.family == "ouster" and structure.grid.cols != layout.columns:
            # Another lidar mode of the same sensor: the beams are what matter, say so.
            m = compare_rows(structure.row_elevations, layout)
            return Match(m.ok, m.detail + f" ({structure.grid.cols} columns, the layout's "
                                          f"mode has {layout.columns})", m.error, True)
        return compare_rows(structure.row_elevations, layout)
    if structure.ring_elevations is not None:
        return compare_rows(structure.ring_elevations, layout)
    if structure.cloud_elevations is not None:
        return compare_cloud(structure.cloud_elevations, layout)
    return Match(None, "no returns to compare")


def assess(
    name: str, profile: SensorProfile, structure: ScanStructure, scan: Scan,
    evidence: IntensityEvidence, *, check_units: bool = True,
) -> Assessment:
    """How ``scan`` (measured as ``structure``) fits the profile ``name``."""
    layout = layout_of(name, profile.layout)
    match = compare(structure, layout) if layout is not None else None
    scale = None
    if check_units:
        scale = profile.detect_intensity_scale(scan.intensity, evidence)
        ok, seen = units_compatible(profile, scan.intensity, evidence, scale)
    else:
        ok, seen = True, "intensity scale given by the client"
    near, near_seen = distance_compatible(profile, structure)
    return Assessment(name, layout, match, ok, seen, profile.intensity_units, scale, near,
                      near_seen, profile.max_range_m)


def _decision(name: str, reason: str, structure: ScanStructure,
              assessment: Assessment | None = None) -> RoutingDecision:
    return RoutingDecision(name, reason, structure.grid, structure.grid_checked,
                           None if assessment is None else assessment.intensity_scale)


def _no_returns_decision(profiles: Mapping[str, SensorProfile], structure: ScanStructure,
                         why: str) -> RoutingDecision:
    """Every point gets label 0: the profile whose beam layout the returns match, if any
    (the answer then names the scan's own sensor), else the first reference profile."""
    for name, profile in profiles.items():
        layout = layout_of(name, profile.layout)
        if structure.returns and layout is not None and compare(structure, layout).ok:
            return _decision(name, f"{why}: every point gets label 0", structure)
    references = [n for n, p in profiles.items() if p.reference_profile is None]
    name = references[0] if references else next(iter(profiles))
    return _decision(name, f"{why}: every point gets label 0", structure)


def _reason(structure: ScanStructure, chosen: Assessment, others: list[str]) -> str:
    assert chosen.structure is not None
    if structure.grid is not None:
        shape = f"organised {structure.grid.rows}x{structure.grid.cols} range image " \
                f"({structure.grid.order})"
    elif structure.ring_elevations is not None:
        shape = f"unorganised, {structure.ring_elevations.size} rings"
    else:
        shape = "unorganised"
    text = f"{shape}: {chosen.structure.detail}; {chosen.units_seen}, {chosen.units} units"
    if others:
        text += f"; also matches {', '.join(others)}"
    return text


def route(
    scan: Scan, profiles: Mapping[str, SensorProfile], *, intensity_scale: float | None = None,
    evidence: IntensityEvidence | None = None,
) -> RoutingDecision:
    """Choose one of ``profiles`` (by name) for ``scan`` (``evidence``: its intensity's, when
    the caller has it).

    Raises:
        InvalidParameter: no profile is loaded.
        NoMatchingProfile: none matches; its ``candidates`` say what each expects.
    """
    if not profiles:
        raise InvalidParameter("no sensor profile is loaded; name one with ?sensor=")
    structure = measure(scan, profiles.values())
    evidence = evidence or intensity_evidence(scan.intensity)
    if structure.returns == 0 or evidence.count == 0:
        why = ("no returns" if structure.returns == 0 else
               "no usable intensity (none is finite and within any profile's units)")
        return _no_returns_decision(profiles, structure, why)
    found = [assess(n, p, structure, scan, evidence, check_units=intensity_scale is None)
             for n, p in profiles.items()]
    # The closest layout wins, not the first name: a profile onboarded from a sensor's own
    # metadata gets that sensor's scans although a shipped profile of its model matches too.
    matches = sorted((a for a in found if a.matches), key=lambda a: a.rank)
    if not matches and all(a.structure is None or a.structure.ok is None for a in found):
        # A handful of returns (a degenerate upload): no sensor can be told from them, and
        # refusing would not make them labelable; said so in the decision.
        return _no_returns_decision(profiles, structure,
                                    f"too few returns ({structure.returns}) to tell the sensor")
    if matches:
        return _decision(matches[0].name,
                         _reason(structure, matches[0], [a.name for a in matches[1:]]),
                         structure, matches[0])
    if not any(a.distance_ok for a in found):
        # The most actionable problem (and one the beams cannot show: they are angles).
        raise NoMatchingProfile(
            _fit(f"{found[0].distance_seen}, beyond every profile's range: {METRES_HINT} "
                 "(millimetres / 1000, centimetres / 100)"),
            [a.candidate() for a in found],
        )
    raise NoMatchingProfile(
        _fit(f"no sensor profile matches this scan ({structure.describe()}); the candidates "
             f"say what each profile expects; {REGISTER_HINT}",
             f"no sensor profile matches this scan; the candidates say what each profile "
             f"expects; {REGISTER_HINT}"),
        [a.candidate() for a in found],
    )


#: What to do about a scan that contradicts the profile it was sent to: segmenting it.
SEGMENT_ADVICE = f"omit sensor= to route it, or {REGISTER_HINT}"
#: The same for a scan a fit of the profile is to use: a fit needs its own sensor's scans.
FIT_ADVICE = f"fit it into its own sensor's profile, or {REGISTER_HINT}"


def check_explicit(
    scan: Scan, name: str, profile: SensorProfile, *, intensity_scale: float | None = None,
    evidence: IntensityEvidence | None = None, advice: str = SEGMENT_ADVICE,
) -> RoutingDecision:
    """The decision for ``sensor=name`` (``evidence`` as in :func:`route`); NoMatchingProfile
    (an InvalidParameter, 422) when the scan contradicts it: its message says what was seen
    and expected, then ``advice``; its one candidate (the named profile) carries every
    mismatch with the numbers.

    A contradiction is a measured structure that does not match the profile's layout (another
    beam count, other beam elevations) or intensity values outside its units (not checked when
    the client gives ``intensity_scale``). Profiles without a layout, and scans without a
    return, are never refused.
    """
    structure = measure(scan, [profile])
    evidence = evidence or intensity_evidence(scan.intensity)
    if structure.returns == 0 or evidence.count == 0:
        return _decision(name, "explicit", structure)
    a = assess(name, profile, structure, scan, evidence, check_units=intensity_scale is None)
    if not a.distance_ok:
        raise NoMatchingProfile(
            _fit(f"{a.distance_seen}, beyond the {a.max_range_m:g} m range of profile "
                 f"{name!r}: {METRES_HINT} (millimetres / 1000)"),
            [a.candidate()],
        )
    # (what the profile expects, what was measured against it), the structure first.
    problems: list[tuple[str, str]] = []
    if a.structure is not None and a.structure.ok is False:
        assert a.layout is not None
        problems.append((a.layout.describe(), a.structure.detail))
    if not a.units_ok:
        problems.append((f"intensity in {a.units} units", f"{a.units_seen}"))
    if problems:
        expects, detail = problems[0]
        seen = structure.describe()
        tail = advice
        raise NoMatchingProfile(
            _fit(f"the scan is {seen}, but profile {name!r} expects {expects} ({detail}); "
                 f"{tail}",
                 f"the scan is {seen}, but profile {name!r} expects {expects}; {tail}",
                 f"the scan contradicts profile {name!r} (see candidates); {tail}"),
            [a.candidate()],
        )
    return _decision(name, "explicit", structure, a)


def _fit(*variants: str) -> str:
    """The first (most detailed) of ``variants`` within :data:`MAX_MESSAGE_CHARS`, else the
    last one cut to it."""
    for text in variants:
        if len(text) <= MAX_MESSAGE_CHARS:
            return text
    return variants[-1][: MAX_MESSAGE_CHARS - 3] + "..."


def summarise(structure: ScanStructure) -> dict[str, Any]:
    """A JSON-able view of a measured structure (for reports and the CLI)."""
    out: dict[str, Any] = {"points": structure.points, "returns": structure.returns,
                           "description": structure.describe()}
    if structure.grid is not None:
        out["grid"] = [structure.grid.rows, structure.grid.cols, structure.grid.order]
    el = structure.row_elevations if structure.grid is not None else structure.ring_elevations
    if el is not None and np.isfinite(el).any():
        out["elevation_span_deg"] = [round(float(np.nanmax(el)), 2),
                                     round(float(np.nanmin(el)), 2)]
    return out
