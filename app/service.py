"""The service's operations, independent of HTTP: what every route (and the CLI) calls.

Routes decode a request into scans and parameters, call one method here, and encode the answer;
nothing here knows about FastAPI.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from app.config import Settings
from app.errors import (
    Conflict,
    InvalidParameter,
    ModelLoadError,
    NoMatchingProfile,
    NotFound,
    PayloadTooLarge,
)
from app.fitting.cluster import ScanMapper
from app.fitting.fit_cache import FitCache
from app.fitting.fused_stream import Progress
from app.fitting.profile_fit import FittedVersion
from app.fitting.refit import refit_fused, refit_modes, refit_q
from app.fitting.scans import ScanItem
from app.formats._common import quoted
from app.pipeline.routing import (
    FIT_ADVICE,
    SEGMENT_ADVICE,
    RoutingDecision,
    check_explicit,
    route,
)
from app.pipeline.segmenter import (
    MODES_FILE,
    PROFILE_FILE,
    Q_FILE,
    REPORT_FILE,
    Segmenter,
    SegmentResult,
)
from app.profiles import EgoBox, SensorProfile
from app.registry import ProfileRegistry, ProfileState
from app.scan import (
    IntensityEvidence,
    Scan,
    check_intensity_scale,
    check_scale_fits,
    intensity_evidence,
    mask_impossible_intensity,
)
from app.sensors.layout import BeamLayout
from app.store import ModelStore, parse_version

Labels = np.ndarray


def _streamed(fitted: FittedVersion, items: Sequence[ScanItem]) -> dict[str, Any]:
    """What a fit over scan files adds to its answer: scans used, scans skipped (uploads are
    never skipped: a bad upload is refused)."""
    if not items:
        return {}
    return {"scans": fitted.summary.get("scans"), "skipped": fitted.summary.get("skipped", [])}


def intensity_limit(profile: SensorProfile, intensity_scale: float | None) -> float:
    """The largest plausible intensity in the units a client sends for ``profile``.

    Raw units top out at ``max_raw_intensity``; a detected normalisation (raw / s, s >= 1) only
    shrinks values, and an explicit ``intensity_scale`` s means the values are raw / s.
    """
    if intensity_scale is not None and np.isfinite(intensity_scale) and intensity_scale > 0:
        return profile.max_raw_intensity / float(intensity_scale)
    return profile.max_raw_intensity


RefitKind = Literal["modes", "fused", "q"]


@dataclass(frozen=True)
class RefitBases:
    """The files a refit starts from: the profile's serving version, and for Q(r) its
    reference sensor's (plain bytes: a refit may run in another process), with their version
    numbers (the new version's report names what it was fitted from)."""

    base: dict[str, bytes]
    reference: dict[str, bytes] | None = None
    base_version: int | None = None
    reference_version: int | None = None


def checked_scan(
    scan: Scan, name: str, profile: SensorProfile, *, intensity_scale: float | None = None,
    raw: IntensityEvidence | None = None, advice: str = SEGMENT_ADVICE,
) -> tuple[Scan, RoutingDecision]:
    """``scan`` with the intensities no sensor of ``profile`` can return masked, and the
    decision for ``sensor=name``; NoMatchingProfile when the scan contradicts the profile's beam
    layout or units (:func:`check_explicit`). ``raw``: the evidence of the scan's own
    intensities, when the caller has it. What ``/segment?sensor=`` and every refit upload go
    through, so a scan one accepts the other does too."""
    raw = intensity_evidence(scan.intensity) if raw is None else raw
    masked = mask_impossible_intensity(scan, intensity_limit(profile, intensity_scale), raw)
    decision = check_explicit(masked, name, profile, intensity_scale=intensity_scale,
                              evidence=raw if masked is scan else None, advice=advice)
    return masked, decision


def checked_fit_scan(scan: Scan, profile: SensorProfile, what: str) -> Scan:
    """A scan a fit of ``profile`` is to use (an upload, or a scan file a streamed fit reads),
    masked as :func:`checked_scan` masks it; refused (NoMatchingProfile, ``what`` naming the
    scan) when it contradicts the profile it is to calibrate: a version fitted from another
    sensor's scan is published for good (an OS1-64 scan sent as a VLP-32C's gave Q = 65535)."""
    try:
        return checked_scan(scan, profile.name, profile, advice=FIT_ADVICE)[0]
    except NoMatchingProfile as exc:
        raise NoMatchingProfile(f"{what} is not a scan of {profile.name}: {exc}",
                                exc.candidates) from exc


def fit_refit(
    kind: RefitKind, bases: RefitBases, sets: Sequence[tuple[Any, ...]], *,
    ontology: str = "rellis", items: Sequence[ScanItem] = (), mapper: ScanMapper | None = None,
    cache: FitCache | None = None, skip_bad: bool = False, progress: Progress[Any] | None = None,
) -> FittedVersion:
    """The CPU-heavy half of a refit (nothing published; no service state, so it can run in
    a child process): ``modes`` / ``fused`` from (scan, labels) pairs in ``ontology`` and/or
    scan files ``items`` (streamed, see :meth:`LidarSegService.calibrate_fused`), ``q`` from
    (ouster scan, labels, velodyne scan, labels) sets. Each scan goes through
    :func:`checked_fit_scan` with its own profile: its impossible intensities masked, refused
    (NoMatchingProfile, 422) when it contradicts the profile; uploads here, before any work,
    and every scan of ``items`` as the streamed fit reads it (the CLI's files: a bad one
    stops the fit with exit 2, or is left out with ``skip_bad``)."""
    profile = SensorProfile.model_validate_json(bases.base[PROFILE_FILE])
    if kind == "q":
        if not sets:
            raise InvalidParameter(
                "upload at least one set of ouster_scan, ouster_labels, velodyne_scan, "
                "velodyne_labels parts"
            )
        assert bases.reference is not None, "a Q(r) refit needs the reference sensor's files"
        reference = SensorProfile.model_validate_json(bases.reference[PROFILE_FILE])
        quads = [(checked_fit_scan(os_scan, reference, f"set {i}, the Ouster scan"), os_labels,
                  checked_fit_scan(vel_scan, profile, f"set {i}, the Velodyne scan"), vel_labels)
                 for i, (os_scan, os_labels, vel_scan, vel_labels) in enumerate(sets, start=1)]
        return refit_q(bases.base, bases.reference, quads,
                       reference_version=bases.reference_version)
    if not sets and not items:
        raise InvalidParameter("upload at least one pair of 'scan' and 'labels' parts")
    pairs = [(checked_fit_scan(scan, profile, f"set {i}, the scan"), labels)
             for i, (scan, labels) in enumerate(sets, start=1)]
    refit = refit_modes if kind == "modes" else refit_fused
    return refit(bases.base, pairs, ontology=ontology, items=items, mapper=mapper, cache=cache,
                 skip_bad=skip_bad, progress=progress, check=checked_fit_scan,
                 base_version=bases.base_version)


@dataclass(frozen=True)
class ProfilePlan:
    """A checked registration (:meth:`LidarSegService.plan_profile`), as plain data: the new
    profile's name, its base (name, version, files), the new sensor's layout, the metadata or
    calibration file it came from (file name, bytes), and the reference sensor's profile when
    Q(r) is to be fitted on paired scans."""

    name: str
    base: str
    base_version: int
    base_files: dict[str, bytes]
    layout: BeamLayout
    source: tuple[str, bytes]
    reference: SensorProfile | None = None


def fit_profile(
    plan: ProfilePlan, pairs: Sequence[tuple[Scan, Labels, Scan, Labels]] = ()
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """The files and report of ``plan``'s version 1 (nothing published; no service state, so
    it can run in a child process). Each pair's scans go through :func:`checked_scan` with
    their own sensor's profile (the reference's, the new one's), as a Q(r) refit's do: a scan
    of a third sensor is refused (NoMatchingProfile, 422) rather than fitted."""
    from app.sensors.onboarding import build_profile_files, derived_profile

    checked = list(pairs)
    if pairs:
        assert plan.reference is not None, "paired scans need the reference sensor's profile"
        new = derived_profile(plan.name, plan.base, plan.base_files, plan.layout)
        checked = [(checked_fit_scan(ref_scan, plan.reference, f"set {i}, the reference scan"),
                    ref_labels, checked_fit_scan(new_scan, new, f"set {i}, the new sensor's scan"),
                    new_labels)
                   for i, (ref_scan, ref_labels, new_scan, new_labels) in enumerate(pairs, 1)]
    return build_profile_files(plan.name, plan.base, plan.base_version, plan.base_files,
                               plan.layout, source_file=plan.source, pairs=checked,
                               reference=plan.reference)


class LidarSegService:
    """Segmentation, profile inspection and calibration over one model store."""

    def __init__(self, settings: Settings, store: ModelStore | None = None) -> None:
        self.settings = settings
        self.store = store if store is not None else ModelStore(settings.store)
        self.registry = ProfileRegistry(self.store, threads=settings.ort_threads)
        self._activation = threading.Lock()

    # ------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Load every active profile (a bad one is refused and reported by ``readiness``)."""
        self.registry.refresh()

    def refresh(self) -> list[str]:
        return self.registry.refresh()

    def readiness(self) -> tuple[bool, dict[str, Any]]:
        """(ready, body): ready once every profile in the store serves a version."""
        profiles = {}
        for name in self.registry.names():
            st = self.registry.state(name)
            profiles[name] = {"active": st.active, "serving": st.loaded, "error": st.error}
        return self.registry.ready, {"ready": self.registry.ready, "profiles": profiles}

    # ------------------------------------------------------------- segmenting
    def segment(
        self, scan: Scan, *, sensor: str | None, intensity_scale: float | None,
        ego_box: EgoBox | Literal["profile"] | None = "profile",
        min_confidence: float | None = None, want_confidence: bool = False,
    ) -> tuple[SegmentResult, RoutingDecision]:
        """Label ``scan`` with the named profile, or the one :func:`route` picks; ``ego_box``,
        ``min_confidence`` and ``want_confidence`` as in :meth:`Segmenter.segment`."""
        if len(scan) > self.settings.max_points:
            raise PayloadTooLarge(
                f"the scan has {len(scan)} points; the limit is {self.settings.max_points}"
            )
        if intensity_scale is not None:  # before any limit is derived from it
            intensity_scale = check_intensity_scale(intensity_scale)
        original = scan.intensity
        # One pass over the intensity values serves the masks, the routing and the scale
        # detection while no value is impossible (the usual scan).
        raw = intensity_evidence(scan.intensity)
        if sensor is None:
            serving = self.registry.serving()
            profiles = {n: s.profile for n, s in serving.items()}
            # Impossible for every profile: must not sway the routing evidence either.
            widest = max((intensity_limit(p, intensity_scale) for p in profiles.values()),
                         default=np.inf)
            routed = mask_impossible_intensity(scan, widest, raw)
            decision = route(routed, profiles, intensity_scale=intensity_scale,
                             evidence=raw if routed is scan else None)
            seg = self.registry.get(decision.profile)
            scan = mask_impossible_intensity(
                scan, intensity_limit(seg.profile, intensity_scale), raw)
        else:
            seg = self.registry.get(sensor)
            # A scan that contradicts the named profile's beam layout or units is refused;
            # the one it accepts is already masked with this profile's limit.
            routed, decision = checked_scan(scan, sensor, seg.profile,
                                            intensity_scale=intensity_scale, raw=raw)
            scan = routed
        if intensity_scale is not None:
            check_scale_fits(original, intensity_scale, seg.profile.max_raw_intensity,
                             seg.profile.name)
        if decision.grid is not None and scan.grid is None:
            # e.g. an ouster-sdk (beam-major) frame
            scan = scan.with_grid(decision.grid, checked=decision.grid_checked)
        scale = intensity_scale
        if scale is None and scan.intensity is routed.intensity:
            scale = decision.intensity_scale  # detected from these very values
        return seg.segment(scan, intensity_scale=scale, ego_box=ego_box,
                           min_confidence=min_confidence,
                           want_confidence=want_confidence), decision

    # ------------------------------------------------------------- inspection
    def profiles_summary(self) -> list[dict[str, Any]]:
        out = []
        for name in self.store.profiles():
            st = self.registry.state(name)
            out.append(
                {
                    "name": name,
                    "versions": self.store.versions(name),
                    "active": st.active,
                    "serving": st.loaded,
                    "error": st.error,
                }
            )
        return out

    def profile_detail(self, name: str) -> dict[str, Any]:
        if not self.store.has_profile(name):
            raise NotFound(f"unknown sensor profile {quoted(name)}; see GET /profiles for the list")
        st = self.registry.state(name)
        detail: dict[str, Any] = {
            "name": name,
            "versions": self.store.versions(name),
            "active": st.active,
            "serving": st.loaded,
            "error": st.error,
        }
        version = st.loaded or st.active
        if version is not None:
            detail["parameters"] = json.loads(self.store.read_file(name, version, PROFILE_FILE))
            detail["modes"] = json.loads(self.store.read_file(name, version, MODES_FILE))
            if Q_FILE in self.store.checksums(name, version):
                detail["q"] = json.loads(self.store.read_file(name, version, Q_FILE))
        return detail

    def report(self, name: str, version: int) -> dict[str, Any]:
        """The report.json of one version."""
        data: dict[str, Any] = json.loads(
            self.store.read_file(name, parse_version(version), REPORT_FILE)
        )
        return data

    # ------------------------------------------------------------- calibrating
    def _base_version(self, name: str) -> int:
        """The version a refit starts from: the serving one (else the active one)."""
        if not self.store.has_profile(name):
            raise NotFound(f"unknown sensor profile {quoted(name)}; see GET /profiles for the list")
        st = self.registry.state(name)
        version = st.loaded or st.active
        if version is None:
            raise NotFound(f"profile {name!r} has no active version to refit from")
        return version

    def _base_files(self, name: str) -> dict[str, bytes]:
        """Files of the version a refit starts from (:meth:`_base_version`)."""
        return self.store.verify(name, self._base_version(name))

    def _publish(self, name: str, fitted: FittedVersion, activate: bool) -> int:
        if not activate:
            return self.store.publish(name, fitted.files, activate=False)
        with self._activation:  # see activate()
            version = self.store.publish(name, fitted.files, activate=True)
            self.registry.refresh()
        return version

    def refit_bases(self, kind: RefitKind, sensor: str) -> RefitBases:
        """The version files a ``kind`` refit of ``sensor`` starts from (the serving version,
        and for Q(r) the reference sensor's too); NotFound / InvalidParameter when there is
        none or the kind does not apply. Quick: call it before accepting uploads' work."""
        version = self._base_version(sensor)
        base = self.store.verify(sensor, version)
        if kind != "q":
            return RefitBases(base, base_version=version)
        profile = SensorProfile.model_validate_json(base[PROFILE_FILE])
        if profile.reference_profile is None:
            raise InvalidParameter(
                f"profile {sensor!r} is a reference sensor; Q(r) is fitted for sensors that map "
                "onto it (e.g. velodyne-vlp32c)"
            )
        ref_version = self._base_version(profile.reference_profile)
        return RefitBases(base, self.store.verify(profile.reference_profile, ref_version),
                          base_version=version, reference_version=ref_version)

    def publish_refit(
        self, kind: RefitKind, sensor: str, fitted: FittedVersion, *, activate: bool,
        items: Sequence[ScanItem] = (),
    ) -> dict[str, Any]:
        """Publish a fitted version of ``sensor`` (see :func:`fit_refit`); the answer of a
        refit: the new version and what was fitted, with its report."""
        version = self._publish(sensor, fitted, activate)
        head = {"sensor": sensor, "version": version, "active": activate}
        if kind == "modes":
            return {**head, "modes": fitted.summary["modes"], **_streamed(fitted, items),
                    "report": fitted.report}
        if kind == "fused":
            return {**head, "classifier": fitted.summary["classifier"],
                    "validation": fitted.summary.get("validation"), **_streamed(fitted, items),
                    "report": fitted.report}
        return {**head, "coefficients": fitted.summary["coefficients"],
                "domain": fitted.summary["domain"], "report": fitted.report}

    def _calibrate(
        self, kind: RefitKind, sensor: str, sets: Sequence[tuple[Any, ...]], activate: bool,
        **fit: Any,
    ) -> dict[str, Any]:
        fitted = fit_refit(kind, self.refit_bases(kind, sensor), sets, **fit)
        return self.publish_refit(kind, sensor, fitted, activate=activate,
                                  items=fit.get("items", ()))

    def calibrate_modes(
        self, sensor: str, pairs: list[tuple[Scan, Labels]], *, activate: bool,
        ontology: str = "rellis", items: Sequence[ScanItem] = (),
        mapper: ScanMapper | None = None, cache: FitCache | None = None,
        skip_bad: bool = False, progress: Progress[Any] | None = None,
    ) -> dict[str, Any]:
        """Refit ``sensor``'s mode table from labelled scans (ids in ``ontology``:
        ``"rellis"`` or ``"semantickitti"``): uploaded ``pairs`` and/or scan files ``items``,
        streamed scan by scan like :meth:`calibrate_fused`; publish a new version."""
        return self._calibrate("modes", sensor, pairs, activate, ontology=ontology, items=items,
                               mapper=mapper, cache=cache, skip_bad=skip_bad, progress=progress)

    def calibrate_fused(
        self, sensor: str, pairs: list[tuple[Scan, Labels]], *, activate: bool,
        ontology: str = "rellis", items: Sequence[ScanItem] = (),
        mapper: ScanMapper | None = None, cache: FitCache | None = None,
        skip_bad: bool = False, progress: Progress[Any] | None = None,
    ) -> dict[str, Any]:
        """Refit ``sensor``'s fused intensity+geometry classifier from labelled scans (ids in
        ``ontology``): uploaded ``pairs`` and/or scan files ``items``, streamed scan by scan
        (``mapper``: where the per-scan work runs; ``cache``: resumable; ``skip_bad``: leave
        out unreadable scans); publish a new version.

        The profile then selects whichever classifier (fused or mode table) validates better
        on held-out parts of the scans; the answer says which.
        """
        return self._calibrate("fused", sensor, pairs, activate, ontology=ontology, items=items,
                               mapper=mapper, cache=cache, skip_bad=skip_bad, progress=progress)

    def calibrate_q(
        self, sensor: str, sets: list[tuple[Scan, Labels, Scan, Labels]], *, activate: bool
    ) -> dict[str, Any]:
        """Refit ``sensor``'s Q(r) from paired labelled Ouster/Velodyne scans."""
        return self._calibrate("q", sensor, sets, activate)

    def activate(self, name: str, version: int) -> dict[str, Any]:
        """Make ``version`` of ``name`` active (rollback); refused if it does not load."""
        version = parse_version(version)
        try:
            files = self.store.verify(name, version)
            Segmenter.from_files(files, version=version)  # one that cannot load never activates
        except ModelLoadError as exc:
            raise InvalidParameter(
                f"version {version} of {name!r} cannot be activated: {exc}; the active version "
                "is unchanged"
            ) from exc
        # One activation at a time in this process, and the registry refreshed under the
        # store's lock of the profile: the answer is this request's own change (concurrent
        # ones answered {"active": 1, "serving": 2}, another's write read back: within one
        # process, then across workers, 2 of 48).
        def refreshed() -> ProfileState:
            self.registry.refresh()
            return self.registry.state(name)

        with self._activation:
            st = self.store.set_active(name, version, then=refreshed)
        assert st is not None
        return {"name": name, "active": st.active, "serving": st.loaded}

    # ------------------------------------------------------------- onboarding
    def create_profile(
        self, name: str, base: str, *, ouster_metadata: Any = None,
        velodyne_calibration: str | bytes | None = None,
        pairs: Sequence[tuple[Scan, Labels, Scan, Labels]] = (),
    ) -> dict[str, Any]:
        """Register a new sensor: version 1 (active) of profile ``name`` from ``base``'s models.

        Exactly one of ``ouster_metadata`` (the sensor's metadata JSON: text, bytes or the
        parsed object, read by ouster-sdk) and ``velodyne_calibration`` (the ROS driver's YAML
        text) describes the sensor (:mod:`app.sensors.onboarding`). ``pairs``: labelled
        (reference scan, labels, new sensor's scan, labels) sets of the same scenes, the
        reference being ``base``'s reference profile (or ``base``); Q(r) is fitted on them
        instead of the default. Raises Conflict (409) for an existing name, InvalidParameter
        (422) for bad metadata, a bad name or base, or pairs that give no fit, and
        NoMatchingProfile (422) for a pair's scan of another sensor; the store is unchanged
        then. The three steps (:meth:`plan_profile`, :func:`fit_profile`,
        :meth:`publish_profile`) are what ``POST /profiles`` runs, the fit in a child process.
        """
        plan = self.plan_profile(name, base, ouster_metadata=ouster_metadata,
                                 velodyne_calibration=velodyne_calibration,
                                 with_pairs=bool(pairs))
        files, report = fit_profile(plan, pairs)
        return self.publish_profile(plan, files, report)

    def plan_profile(
        self, name: str, base: str, *, ouster_metadata: Any = None,
        velodyne_calibration: str | bytes | None = None, with_pairs: bool = False,
    ) -> ProfilePlan:
        """Everything a registration is built from, checked (the errors of
        :meth:`create_profile`, except the pairs'); cheap: metadata parsing and file reads."""
        from app.sensors.onboarding import CALIBRATION_FILE, METADATA_FILE
        from app.store import PROFILE_NAME

        if not isinstance(name, str) or not PROFILE_NAME.fullmatch(name):
            raise InvalidParameter(
                "name must be 1-63 lower-case letters, digits and '-', starting with a letter "
                f"or digit, got {quoted(str(name))}"
            )
        if (ouster_metadata is None) == (velodyne_calibration is None):
            raise InvalidParameter(
                "give exactly one of ouster_metadata (the sensor's metadata JSON) and "
                "velodyne_calibration (the ROS driver's calibration YAML text)"
            )
        if self.store.has_profile(name):
            raise Conflict(f"a profile named {name!r} already exists; choose another name")
        if not isinstance(base, str) or not self.store.has_profile(base):
            raise InvalidParameter(
                f"'from' must name an existing profile to inherit models from, got "
                f"{quoted(str(base))}; see GET /profiles"
            )
        st = self.registry.state(base)
        base_version = st.loaded or st.active
        if base_version is None:
            raise InvalidParameter(f"profile {base!r} has no active version to inherit from")
        base_files = self.store.verify(base, base_version)
        if ouster_metadata is not None:
            from app.sensors.ouster import layout_from_metadata

            layout = layout_from_metadata(ouster_metadata)
            raw = (json.dumps(ouster_metadata, indent=2).encode()
                   if isinstance(ouster_metadata, dict) else
                   ouster_metadata if isinstance(ouster_metadata, bytes)
                   else str(ouster_metadata).encode())
            source = (METADATA_FILE, raw)
        else:
            from app.sensors.velodyne import layout_from_calibration

            assert velodyne_calibration is not None
            layout = layout_from_calibration(velodyne_calibration)
            raw = (velodyne_calibration if isinstance(velodyne_calibration, bytes)
                   else velodyne_calibration.encode())
            source = (CALIBRATION_FILE, raw)
        reference = None
        if with_pairs:
            ref_name = (SensorProfile.model_validate_json(base_files[PROFILE_FILE])
                        .reference_profile or base)
            reference = SensorProfile.model_validate_json(
                self._base_files(ref_name)[PROFILE_FILE])
        return ProfilePlan(name, base, base_version, base_files, layout, source, reference)

    def publish_profile(self, plan: ProfilePlan, files: dict[str, bytes],
                        report: dict[str, Any]) -> dict[str, Any]:
        """Publish version 1 of ``plan``'s profile, active (Conflict if the name was taken
        meanwhile), and the answer of :meth:`create_profile`."""
        version = self.store.publish(plan.name, files, activate=True, new_profile=True)
        self.registry.refresh()
        return {"sensor": plan.name, "version": version, "active": True, "from": plan.base,
                "base_version": plan.base_version,
                "layout": plan.layout.model_dump(mode="json"), "report": report}
