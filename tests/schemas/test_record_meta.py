"""Test-record and excitation-design formats: round trips and clear refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from ccert.schemas.documents import SchemaError
from ccert.schemas.excitation_design import ExcitationDesignModel, design_to_model
from ccert.schemas.record_io import (
    load_design,
    load_record,
    load_record_csv,
    make_record,
    save_design,
    save_record,
    save_record_csv,
)
from ccert.schemas.record_meta import RecordMeta
from ccert.workers.excitation import signals, standard_design


def _meta_and_arrays() -> tuple[RecordMeta, np.ndarray, np.ndarray, np.ndarray]:
    d = standard_design(dt=0.5, n_inputs=2, n_period=64, periods=2, n_pre=8, max_bins=6)
    dm = design_to_model(d, plant_outputs=1)
    meta = RecordMeta(
        dt=0.5,
        controller_id="c0",
        output_names=["y1"],
        input_names=["u1"],
        injected_names=["r1", "d1"],
        design=dm,
    )
    w = signals(d, include_pre=False)
    rng = np.random.default_rng(0)
    return meta, w, rng.standard_normal((2, 128, 1)), rng.standard_normal((2, 128, 1))


def test_design_roundtrip_regenerates_identical_signals(tmp_path: Path) -> None:
    d = standard_design(dt=0.5, n_inputs=3, n_period=64, periods=2, n_pre=8, max_bins=6)
    save_design(design_to_model(d), tmp_path / "d.json")
    d2 = load_design(tmp_path / "d.json").to_design()
    np.testing.assert_array_equal(signals(d), signals(d2))
    assert d2.cond_Q == pytest.approx(d.cond_Q)


def test_record_roundtrip_npz_and_csv(tmp_path: Path) -> None:
    meta, w, y, u = _meta_and_arrays()
    rec = make_record(meta, w, y, u)
    save_record(rec, tmp_path / "r.npz")
    r2 = load_record(tmp_path / "r.npz")
    np.testing.assert_array_equal(r2.injected, w)
    np.testing.assert_array_equal(r2.measured, np.concatenate([y, u], axis=2))
    save_record_csv(rec, tmp_path / "r.csv")
    r3 = load_record_csv(tmp_path / "r.csv")
    np.testing.assert_allclose(r3.y, y, rtol=0, atol=0)


def test_validation_errors_are_one_line_and_name_the_field(tmp_path: Path) -> None:
    meta, w, y, u = _meta_and_arrays()
    with pytest.raises(SchemaError, match="y: 100 samples"):
        make_record(meta, w, y[:, :100], u)
    bad = y.copy()
    bad[0, 3, 0] = np.nan
    with pytest.raises(SchemaError, match="non-finite"):
        make_record(meta, w, bad, u)
    with pytest.raises(SchemaError, match="no energy"):
        make_record(meta, np.zeros_like(w) + w * [1, 0], y, u)
    with pytest.raises(SchemaError, match="experiments"):
        make_record(meta, w[:1], y[:1], u[:1])
    with pytest.raises(ValidationError, match="differs from the design"):
        RecordMeta(
            dt=0.25,
            controller_id="c0",
            output_names=["y1"],
            input_names=["u1"],
            injected_names=["r1", "d1"],
            design=meta.design,
        )
    with pytest.raises(ValidationError, match="injected_names"):
        RecordMeta(
            dt=0.5,
            controller_id="c0",
            output_names=["y1"],
            input_names=["u1"],
            injected_names=["r1"],
            design=meta.design,
        )


def test_design_model_refuses_overlap_and_nyquist() -> None:
    d = standard_design(dt=1.0, n_inputs=2, n_period=64, periods=1, max_bins=4)
    raw = design_to_model(d).model_dump()
    raw["method"] = "zippered"
    with pytest.raises(ValidationError, match="disjoint"):
        ExcitationDesignModel.model_validate(raw)
    raw = design_to_model(d).model_dump()
    raw["channels"][0]["bins"][-1] = 40
    raw["channels"][1]["bins"][-1] = 40
    with pytest.raises(ValidationError, match="Nyquist"):
        ExcitationDesignModel.model_validate(raw)
    raw = design_to_model(d).model_dump()
    raw["bogus"] = 1
    with pytest.raises(ValidationError):
        ExcitationDesignModel.model_validate(raw)


def test_nothing_half_stored_on_failure(tmp_path: Path) -> None:
    meta, w, y, u = _meta_and_arrays()
    target = tmp_path / "r.npz"
    with pytest.raises(SchemaError):
        save_record(make_record(meta, w, y[:, :10], u), target)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_upload_priors_take_one_noise_prior_and_the_job_s_priors_one_of_v_bar_or_confidence() -> (
    None
):
    from pydantic import ValidationError

    from ccert.schemas.record_upload import EstimatePriors, UploadPriors

    assert UploadPriors(noise_from_data=0.95).noise_from_data == 0.95
    for bad in (
        {"noise_from_data": 0.95, "noise_amplitude": 1e-4},
        {"noise_from_data": 0.95, "noise_bound": 1.0},
        {"noise_bound": 1.0, "noise_amplitude": 1e-4},
    ):
        with pytest.raises(ValidationError, match="give one of"):
            UploadPriors.model_validate(bad)
    for c in (0.0, 1.0, 1.5):
        with pytest.raises(ValidationError, match="noise_from_data"):
            UploadPriors(noise_from_data=c)
    base = {"envelope": "explicit", "M": 2.0, "rho": 0.9, "u_max": 1.0, "u_bar": 0.0}
    assert EstimatePriors.model_validate({**base, "confidence": 0.9}).noise_bound is None
    for bad in ({}, {"noise_bound": 1.0, "confidence": 0.9}):
        with pytest.raises(ValidationError, match="noise_bound, or confidence"):
            EstimatePriors.model_validate({**base, **bad})
    # the looks of a sequential stop go with a V̄ from the data only, and are ≥ 1
    up = UploadPriors(noise_from_data=0.95, noise_from_data_looks=4)
    assert (up.noise_from_data, up.noise_from_data_looks) == (0.95, 4)
    with pytest.raises(ValidationError, match="noise_from_data_looks needs noise_from_data"):
        UploadPriors(noise_bound=1.0, noise_from_data_looks=4)
    with pytest.raises(ValidationError, match="noise_from_data_looks"):
        UploadPriors(noise_from_data=0.95, noise_from_data_looks=0)
    assert EstimatePriors.model_validate({**base, "confidence": 0.9, "looks": 4}).looks == 4
    assert EstimatePriors.model_validate({**base, "noise_bound": 1.0}).looks == 1
    with pytest.raises(ValidationError, match="looks: only for a V̄ estimated from the data"):
        EstimatePriors.model_validate({**base, "noise_bound": 1.0, "looks": 4})
