"""The feature and model audits' candidates and command line (the audits themselves take
15-35 minutes: ``make feature-audit``, ``make model-audit``)."""

from __future__ import annotations

import pytest

from app.fitting import feature_audit
from app.fitting.feature_audit import FEATURE_SETS, MODEL_SETS, _describe, main
from app.fitting.fused_train import FusedConfig
from app.pipeline.features import DEFAULT_FEATURES


def test_every_model_candidate_is_a_valid_configuration_changing_one_setting() -> None:
    shipped = FusedConfig(features=DEFAULT_FEATURES)
    assert MODEL_SETS["default"] == {}
    for name, over in MODEL_SETS.items():
        cfg = FusedConfig(**{"features": DEFAULT_FEATURES, **over})
        changed = [k for k in over if getattr(cfg, k) != getattr(shipped, k)]
        assert changed == list(over), name  # each override really changes what it names
        assert len(over) <= 1, name


def test_overrides_are_recorded_as_json() -> None:
    assert _describe(MODEL_SETS["2 smoothing passes"]["smoothing"]) == {
        "passes": 2, "centre_weight": 2.0}
    assert _describe((2, 3)) == [2, 3] and _describe(1e-3) == 1e-3


def test_a_set_of_the_other_kind_is_exit_2(capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    def no_audit(*_a: object, **_k: object) -> None:
        raise AssertionError("the audit must not start")

    monkeypatch.setattr(feature_audit, "audit", no_audit)
    assert "catalogue" in FEATURE_SETS and "catalogue" not in MODEL_SETS
    assert main(["--models", "--set", "catalogue"]) == 2
    assert "'catalogue' is not a model set" in capsys.readouterr().err
    assert main(["--set", "l2 1e-3"]) == 2
    assert "'l2 1e-3' is not a feature set" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--set", "no such set"])
    assert exc.value.code == 2
