"""The per-profile pipeline: scan -> per-point features -> labels.

``Segmenter.features`` is the one place that turns a scan into calibrated, per-point physics
(intensity in the reference sensor's raw counts, range, normals, beam vectors, α, ρ̂); the
serving path (``segment``) and every fit (``app.fitting``) use it, so what is fitted is exactly
what is served.

Two classifiers follow, selected by ``SensorProfile.classifier``: ``"modes"`` (the paper's mode
table on ρ̂, points beyond the near range only) and ``"fused"`` (:mod:`app.pipeline.fused`:
intensity + geometry features, an ONNX model and neighbourhood smoothing, every point with a
return labelled). Every version carries the mode table, so the paper path is always available
(``segment(..., classifier="modes")``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter, LidarSegError, ModelLoadError, NotFitted
from app.pipeline.alpha import AlphaModel, AlphaPredictor, GeometricAlpha
from app.pipeline.calibration import calibrated_intensity
from app.pipeline.classify import ModeClassifier, ModeTable
from app.pipeline.fused import FusedClassifier, FusedModel
from app.pipeline.geometry import (
    ORDER_MAX_SHARED_FRACTION,
    estimate_normals,
    grid_is_plausible,
    grid_shifts,
    prepare_points,
    take_rows,
)
from app.profiles import EgoBox, QModel, SensorProfile
from app.reports.ontology import class_name
from app.scan import Grid, Scan, check_intensity_scale
from app.sensors.known import layout_of
from app.sensors.velodyne import rings_from_order

F32 = npt.NDArray[np.float32]

#: File names inside a profile version folder.
PROFILE_FILE = "profile.json"
ALPHA_FILE = "alpha.onnx"
MODES_FILE = "modes.json"
Q_FILE = "q.json"
FUSED_FILE = "fused.onnx"
REPORT_FILE = "report.json"

ClassifierKind = Literal["modes", "fused"]
_GEOMETRIC = GeometricAlpha()


@dataclass
class ScanFeatures:
    """Per-point physics of one scan, all arrays (N, ...) in the scan's order.

    intensity: (N,) f32, raw counts of the reference sensor (Velodyne: after × Q(r)), NaN where
        the input was not finite.
    rng: (N,) f32 metres. valid: (N,) bool, a usable return inside the profile's range limits.
    normals, beams: (N, 3) f32, unit, normals oriented to the sensor (n·l <= 0).
    normal_ok: (N,) bool. selected: (N,) bool, points the calibrated classifier labels
        (valid, normal ok, beyond the near range).
    alpha, reflectivity: (N,) f32, NaN outside ``selected``; α in radians, ρ̂ = I R² / cos α.
        α comes from the profile's α model, except on the fused path, which uses geometric α
        (``alpha_source``): the fused model reads cos α = |n·l| itself, and the α network
        would cost ~6 ms per OS1-64 scan for nothing it uses. Geometric α and its ρ̂ are
        computed on first access (the fused path's labels never read them: 1.7 ms per OS1-64
        scan saved when the response carries labels only); the model's α is computed at once.
    grid: the range-image layout the normals used (None: unorganised).
    alpha_source: ``"model"`` or ``"geometric"``.
    ring: (N,) ring id per point of an unorganised scan of a ``rings_from_order`` profile
        (the scan's own ``ring`` field, else rings recovered from its point order): the rows
        of the fused features' projection (and of the normals' with
        ``normals_from_order_rings``); None otherwise.
    """

    intensity: F32
    rng: F32
    valid: npt.NDArray[np.bool_]
    normals: F32
    beams: F32
    normal_ok: npt.NDArray[np.bool_]
    selected: npt.NDArray[np.bool_]
    intensity_scale: float
    organised: bool
    timing_ms: dict[str, float] = field(default_factory=dict)
    grid: Grid | None = None
    alpha_source: str = "model"
    #: (H,) int64 destagger shifts of an organised scan's normals (reused by the features).
    shifts: npt.NDArray[np.int64] | None = None
    ring: npt.NDArray[np.generic] | None = None
    #: Computes (alpha, reflectivity) when they were not computed up front.
    calibrate: Callable[[ScanFeatures], tuple[F32, F32]] | None = field(default=None, repr=False)
    _calibrated: tuple[F32, F32] | None = field(default=None, repr=False)

    @property
    def alpha(self) -> F32:
        return self._alpha_rho()[0]

    @property
    def reflectivity(self) -> F32:
        return self._alpha_rho()[1]

    def _alpha_rho(self) -> tuple[F32, F32]:
        if self._calibrated is None:
            if self.calibrate is None:
                raise NotFitted("these features carry no angle of incidence")
            self._calibrated = self.calibrate(self)
        return self._calibrated


@dataclass
class SegmentResult:
    """Labels (N,) uint32 (RELLIS ids, 0 = no label) with the features they came from."""

    labels: npt.NDArray[np.uint32]
    features: ScanFeatures
    profile: str
    version: int | None
    #: (N,) float32 per-point confidence of the fused classifier (its top class probability,
    #: NaN without a return), when it was asked for; None otherwise or on the mode path.
    confidence: F32 | None = None

    @property
    def counts(self) -> dict[str, int]:
        ids, n = np.unique(self.labels, return_counts=True)
        return {"unlabelled" if i == 0 else class_name(int(i)): int(c)
                for i, c in zip(ids, n, strict=True)}


class _Clock:
    """Accumulates wall time per stage in milliseconds."""

    def __init__(self) -> None:
        self.timing: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing[stage] = self.timing.get(stage, 0.0) + (now - self._t) * 1e3
        self._t = now


class Segmenter:
    """Composes the paper's pipeline for one sensor profile.

    Args:
        profile: static sensor parameters.
        alpha_model: maps (normals, beams) to α (the ONNX α network, or geometric α).
        classifier: maps ρ̂ to class ids (None: features only, e.g. while fitting).
        q: Velodyne -> Ouster intensity conversion, None for the reference sensor.
        version: store version these parts came from (reported to clients).
        fused: the fused classifier (features -> ONNX -> smoothing), None if the version has
            none; ``profile.classifier == "fused"`` makes :meth:`segment` use it.
    """

    def __init__(
        self,
        profile: SensorProfile,
        alpha_model: AlphaPredictor,
        classifier: ModeClassifier | None,
        q: QModel | None = None,
        version: int | None = None,
        fused: FusedClassifier | None = None,
    ) -> None:
        self.profile = profile
        self.alpha_model = alpha_model
        self.classifier = classifier
        self.q = q
        self.version = version
        self.fused = fused
        self.alpha_max_rad = float(np.deg2rad(profile.alpha_max_deg))
        layout = layout_of(profile.name, profile.layout)
        #: Lasers a laser-major point order must show (None: the profile recovers no rings).
        self.order_beams = layout.beams if profile.rings_from_order and layout else None

    @classmethod
    def from_files(
        cls, files: dict[str, bytes], *, version: int | None = None, threads: int = 1
    ) -> Segmenter:
        """Build from a version's files (filename -> bytes); ModelLoadError if inconsistent."""
        try:
            profile = SensorProfile.model_validate_json(files[PROFILE_FILE])
            alpha = AlphaModel.from_bytes(files[ALPHA_FILE], threads=threads)
            table = ModeTable.from_dict(json.loads(files[MODES_FILE]))
            q = None
            if Q_FILE in files:
                q = QModel.model_validate_json(files[Q_FILE])
            elif profile.reference_profile is not None:
                raise ModelLoadError(f"profile {profile.name} needs {Q_FILE} but has none")
            fused = None
            if FUSED_FILE in files:
                fused = FusedClassifier.from_model(
                    FusedModel.from_bytes(files[FUSED_FILE], threads=threads)
                )
            elif profile.classifier == "fused":
                raise ModelLoadError(
                    f"profile {profile.name} selects the fused classifier but has no {FUSED_FILE}"
                )
        except KeyError as exc:
            raise ModelLoadError(f"profile version is missing {exc.args[0]}") from exc
        except ModelLoadError:
            raise
        except (ValueError, TypeError, LidarSegError) as exc:
            raise ModelLoadError(f"profile version is invalid: {exc}") from exc
        return cls(profile, alpha, ModeClassifier(table), q, version, fused)

    @classmethod
    def from_dir(cls, path: Path, *, version: int | None = None, threads: int = 1) -> Segmenter:
        """Build from a version folder on disk (no checksum check: see ModelStore.verify)."""
        files = {p.name: p.read_bytes() for p in Path(path).iterdir() if p.is_file()}
        return cls.from_files(files, version=version, threads=threads)

    # ------------------------------------------------------------------ stages
    def resolve_scale(self, scan: Scan, intensity_scale: float | None) -> float:
        """The factor applied to the scan's intensity (explicit, or detected from the values)."""
        if intensity_scale is None:
            return self.profile.detect_intensity_scale(scan.intensity)
        return check_intensity_scale(intensity_scale)

    def organise(self, scan: Scan) -> Scan:
        """Attach the profile's range-image grid when the scan's point order really is one."""
        if scan.grid is not None:
            if scan.grid_checked or grid_is_plausible(scan.xyz, scan.grid):
                return scan
            return scan.with_grid(None)
        grid = self.profile.match_grid(len(scan))
        if grid is not None and grid_is_plausible(scan.xyz, grid):
            return scan.with_grid(grid)
        return scan

    def features(
        self, scan: Scan, *, intensity_scale: float | None = None, geometric_alpha: bool = False
    ) -> ScanFeatures:
        """Every per-point quantity of the pipeline up to ρ̂ (see :class:`ScanFeatures`);
        ``geometric_alpha`` uses α = arccos|n·l| instead of the profile's α model."""
        clock = _Clock()
        p = self.profile
        scale = self.resolve_scale(scan, intensity_scale)
        scan = self.organise(scan)
        pts = prepare_points(scan.xyz, scan.intensity, scale, p.min_range_m, p.max_range_m)
        rng, valid, finite, beams = pts.rng, pts.valid, pts.finite, pts.beams
        intensity = pts.intensity
        if self.q is not None:
            intensity = intensity * self.q(np.where(finite, rng, 0.0))
        clock.lap("prepare")

        # Invalid points' coordinates (NaN, 1e30, ...) are never read by the estimators.
        # Measured on every scan, then shared by the normals and the fused features: what a
        # request gets depends on that request alone (geometry.stagger).
        shifts = None if scan.grid is None else grid_shifts(scan.grid, scan.xyz, valid)
        ring, from_order = self._rings(scan)
        if from_order:
            clock.lap("rings")
        if from_order and p.normals_from_order_rings:
            normals, normal_ok = estimate_normals(
                scan, rng, valid, p.normals, shifts, ring=ring,
                # Rings from the order are one turn per laser: cells shared within a ring
                # are the sensor's uneven azimuth steps, not merged sweeps (see geometry).
                max_shared=ORDER_MAX_SHARED_FRACTION,
            )
        else:  # a scan's own ring field is read by estimate_normals itself, as always
            normals, normal_ok = estimate_normals(scan, rng, valid, p.normals, shifts)
        clock.lap("normals")

        selected = valid & normal_ok & (rng > p.near_range_m)
        feats = ScanFeatures(
            intensity=intensity,
            rng=rng,
            valid=valid,
            normals=normals,
            beams=beams,
            normal_ok=normal_ok,
            selected=selected,
            intensity_scale=scale,
            organised=scan.grid is not None,
            timing_ms=clock.timing,
            grid=scan.grid,
            alpha_source="geometric" if geometric_alpha else "model",
            shifts=shifts,
            ring=ring,
            calibrate=self._calibrate,
        )
        if not geometric_alpha:
            _ = feats.reflectivity  # computed and timed now: the mode classifier needs ρ̂
        return feats

    def _rings(self, scan: Scan) -> tuple[npt.NDArray[np.generic] | None, bool]:
        """((N,) ring ids or None, whether they were recovered from the point order) of an
        unorganised scan of a ``rings_from_order`` profile: its own ``ring`` field, else
        :func:`~app.sensors.velodyne.rings_from_order` (None when the order is not laser by
        laser: the normals and features then find the beams as for any other scan)."""
        if self.order_beams is None or scan.grid is not None:
            return None, False
        own = scan.extra.get("ring")
        if own is not None:
            return np.asarray(own), False
        ring = rings_from_order(scan.xyz, self.order_beams)
        return ring, ring is not None

    def _calibrate(self, f: ScanFeatures) -> tuple[F32, F32]:
        """(α, ρ̂) (N,) float32 of the selected points of ``f``, NaN elsewhere; times the
        "alpha" and "calibration" stages into ``f.timing_ms``."""
        t = time.perf_counter()
        idx = np.flatnonzero(f.selected)
        n = f.selected.shape[0]
        alpha = np.full(n, np.nan, dtype=np.float32)
        if f.alpha_source == "geometric":
            alpha[idx] = _GEOMETRIC.predict_at(f.normals, f.beams, idx)
        else:
            alpha[idx] = self.alpha_model.predict(
                take_rows(f.normals, idx), take_rows(f.beams, idx)
            )
        t1 = time.perf_counter()
        reflectivity = np.full(n, np.nan, dtype=np.float32)
        reflectivity[idx] = calibrated_intensity(
            f.intensity[idx], f.rng[idx], alpha[idx], self.alpha_max_rad
        )
        f.timing_ms["alpha"] = (t1 - t) * 1e3
        f.timing_ms["calibration"] = (time.perf_counter() - t1) * 1e3
        return alpha, reflectivity

    @property
    def classifier_kind(self) -> ClassifierKind:
        """The classifier :meth:`segment` uses by default (the profile's choice)."""
        return self.profile.classifier

    def segment(
        self, scan: Scan, *, intensity_scale: float | None = None,
        classifier: ClassifierKind | None = None,
        ego_box: EgoBox | Literal["profile"] | None = "profile",
        min_confidence: float | None = None, want_confidence: bool = False,
    ) -> SegmentResult:
        """One label per input point (RELLIS ids; 0 where no label can be given).

        ``classifier`` overrides the profile's choice (``"modes"``: the paper's mode table,
        points beyond the near range only; ``"fused"``: every point with a return).
        ``ego_box``: the region of the vehicle's own returns, labelled 0 (``"profile"``: the
        profile's; None: none). It masks the labels only: the features and every fitted
        model see the same scan either way.
        ``min_confidence`` (fused path): points whose confidence (the model's top class
        probability) is below it get 0 (None: the profile's ``min_confidence``);
        ``want_confidence`` also returns the per-point confidences.
        """
        kind = self.classifier_kind if classifier is None else classifier
        floor = self.profile.min_confidence if min_confidence is None else float(min_confidence)
        if not (np.isfinite(floor) and 0.0 <= floor <= 1.0):
            raise InvalidParameter(f"min_confidence must be in [0, 1], got {min_confidence}")
        if kind == "fused":
            if self.fused is None:
                raise NotFitted(f"profile {self.profile.name} has no fitted fused classifier")
        elif kind == "modes":
            if self.classifier is None:
                raise NotFitted(f"profile {self.profile.name} has no fitted classifier")
        else:
            raise InvalidParameter(f"classifier must be 'modes' or 'fused', got {kind!r}")
        feats = self.features(scan, intensity_scale=intensity_scale,
                              geometric_alpha=kind == "fused")
        if kind == "fused":
            assert self.fused is not None
            labels, confidence, timing = self.fused.predict(
                scan.xyz, feats, feats.grid, min_confidence=floor,
                want_confidence=want_confidence,
            )
            feats.timing_ms.update(timing)
        else:
            assert self.classifier is not None
            t = time.perf_counter()
            labels = np.zeros(len(scan), dtype=np.uint32)
            idx = np.flatnonzero(feats.selected)
            labels[idx] = self.classifier.predict(feats.reflectivity[idx])
            feats.timing_ms["classify"] = (time.perf_counter() - t) * 1e3
            confidence = None
        box = self.profile.ego_box if isinstance(ego_box, str) else ego_box
        if box is not None:
            t = time.perf_counter()
            labels[box.contains(scan.xyz, feats.rng)] = 0
            feats.timing_ms["ego"] = (time.perf_counter() - t) * 1e3
        return SegmentResult(labels, feats, self.profile.name, self.version,
                             confidence if want_confidence else None)
