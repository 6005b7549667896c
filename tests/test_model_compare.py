"""``model-export compare``: paired bootstrap of two models on the same exposures."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from model_export.cli import main
from model_export.compare import (
    ComparisonError,
    Predictions,
    check_paired,
    load_predictions,
    paired_bootstrap,
    rmse_by_focus,
)
from model_export.metrics import sign_error_fraction


def _truth(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1000.0, 1000.0, n)


def test_identical_models_differ_by_exactly_nothing() -> None:
    t = _truth(500)
    p = t + np.random.default_rng(1).normal(0.0, 30.0, t.size)
    cmp = paired_bootstrap(t, p, p, rng=np.random.default_rng(0), n_resamples=200)
    assert cmp.rmse_difference_nm == 0.0
    assert (cmp.ci_low_nm, cmp.ci_high_nm) == (0.0, 0.0)
    assert cmp.candidate_better_fraction == 0.0


def test_a_candidate_better_on_every_exposure_wins_every_resample() -> None:
    t = _truth(400)
    err = np.random.default_rng(2).normal(0.0, 40.0, t.size)
    cmp = paired_bootstrap(t, t + err, t + 0.5 * err, rng=np.random.default_rng(0), n_resamples=500)
    # halving every error halves the RMSE, in the data and in every resample
    assert cmp.rmse_difference_nm == pytest.approx(-0.5 * cmp.baseline.rmse_nm)
    assert cmp.ci_high_nm < 0.0
    assert cmp.candidate_better_fraction == 1.0
    assert cmp.candidate.rmse_nm == pytest.approx(0.5 * cmp.baseline.rmse_nm)


def test_interval_covers_the_population_difference() -> None:
    # Gaussian errors of 50 and 45 nm: the population RMSE difference is -5 nm
    rng = np.random.default_rng(3)
    t = _truth(20000, seed=4)
    a, b = t + rng.normal(0, 50.0, t.size), t + rng.normal(0, 45.0, t.size)
    cmp = paired_bootstrap(t, a, b, rng=np.random.default_rng(0), n_resamples=400)
    assert cmp.ci_low_nm < -5.0 < cmp.ci_high_nm
    assert cmp.ci_high_nm - cmp.ci_low_nm < 2.0  # about 4 x 0.35 nm at this n


def test_pairing_cancels_the_errors_both_models_share() -> None:
    # A few gross errors that both models make dominate each RMSE; their
    # difference is small and steady, which only a paired resampling sees.
    rng = np.random.default_rng(5)
    t = _truth(2000, seed=6)
    shared = np.where(rng.random(t.size) < 0.02, rng.normal(0, 1500.0, t.size), 0.0)
    a = t + shared + rng.normal(0, 30.0, t.size)
    b = t + shared + rng.normal(0, 20.0, t.size)
    paired = paired_bootstrap(t, a, b, rng=np.random.default_rng(0), n_resamples=1000)
    unpaired = []
    r = np.random.default_rng(1)
    for _ in range(1000):
        ia, ib = r.integers(0, t.size, t.size), r.integers(0, t.size, t.size)
        unpaired.append(np.sqrt(np.mean((b - t)[ib] ** 2)) - np.sqrt(np.mean((a - t)[ia] ** 2)))
    lo, hi = np.percentile(unpaired, [2.5, 97.5])
    assert lo < 0.0 < hi  # separately the models look alike
    assert paired.ci_high_nm < 0.0  # paired, the candidate is better
    assert paired.ci_high_nm - paired.ci_low_nm < 0.25 * (hi - lo)


def test_the_resampling_is_reproducible_from_its_seed() -> None:
    t = _truth(300)
    a = t + np.random.default_rng(7).normal(0, 50.0, t.size)
    b = t + np.random.default_rng(8).normal(0, 50.0, t.size)
    one = paired_bootstrap(t, a, b, rng=np.random.default_rng(11), n_resamples=300)
    two = paired_bootstrap(t, a, b, rng=np.random.default_rng(11), n_resamples=300)
    assert one == two


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"n_resamples": 10}, "n_resamples"), ({"confidence": 1.0}, "confidence")],
)
def test_bootstrap_refuses_bad_parameters(kwargs: dict[str, float], match: str) -> None:
    t = _truth(10)
    with pytest.raises(ValueError, match=match):
        paired_bootstrap(t, t, t, rng=np.random.default_rng(0), **kwargs)  # type: ignore[arg-type]


def test_sign_errors_count_only_beyond_the_limit() -> None:
    t = np.array([-900.0, 800.0, 750.0, 100.0, -50.0])
    p = np.array([900.0, 700.0, -20.0, -100.0, -50.0])
    assert sign_error_fraction(t, p) == pytest.approx(2 / 3)
    assert math.isnan(sign_error_fraction(t[3:], p[3:]))


def test_rmse_by_focus_on_known_values() -> None:
    t = np.array([-150.0, -120.0, 10.0, 100.0, 300.0])
    p = t + np.array([3.0, 4.0, 10.0, -6.0, 1.0])
    got = rmse_by_focus(t, p, [-200.0, -100.0, 0.0, 100.0])
    # [-200,-100): 3 and 4; [-100,0): none; [0,100]: 10 and -6 (upper edge kept); 300 outside
    np.testing.assert_allclose(got, [np.sqrt(12.5), np.nan, np.sqrt(68.0)])


def _write(path: Path, **arrays: np.ndarray) -> Path:
    # savez's stub has an allow_pickle: bool keyword that **arrays could fill (as in evaluate)
    kw: dict[str, Any] = arrays
    with open(path, "wb") as f:
        np.savez(f, **kw)
    return path


def test_load_refuses_what_evaluate_did_not_write(tmp_path: Path) -> None:
    with pytest.raises(ComparisonError, match=r"no predictions\.npz"):
        load_predictions(tmp_path)
    (tmp_path / "junk.npz").write_text("not an archive")
    with pytest.raises(ComparisonError, match=r"not a readable \.npz"):
        load_predictions(tmp_path / "junk.npz")
    f = _write(tmp_path / "p.npz", true_nm=np.zeros(3))
    with pytest.raises(ComparisonError, match="has no pred_nm"):
        load_predictions(f)
    f = _write(tmp_path / "q.npz", true_nm=np.zeros(3), pred_nm=np.zeros(2))
    with pytest.raises(ComparisonError, match="must be equal"):
        load_predictions(f)
    f = _write(tmp_path / "r.npz", true_nm=np.zeros(2), pred_nm=np.array([0.0, np.nan]))
    with pytest.raises(ComparisonError, match="NaN"):
        load_predictions(f)
    np.save(tmp_path / "single.npy", np.zeros(3))  # an array, not an archive
    with pytest.raises(ComparisonError, match="not an archive"):
        load_predictions(tmp_path / "single.npy")
    whole = _write(tmp_path / "w.npz", true_nm=np.zeros(3), pred_nm=np.zeros(3)).read_bytes()
    (tmp_path / "cut.npz").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ComparisonError, match=r"not a readable \.npz"):
        load_predictions(tmp_path / "cut.npz")
    f = _write(tmp_path / "k.npz", true_nm=np.zeros(3), pred_nm=np.zeros(3), seed=np.zeros(3),
               batch=np.zeros(2))  # fmt: skip
    with pytest.raises(ComparisonError, match="seed/batch hold 3/2 rows"):
        load_predictions(f)


def test_pairs_must_be_the_same_exposures(tmp_path: Path) -> None:
    t = _truth(5)
    keys = np.array([[1, 0], [1, 0], [1, 1], [1, 1], [1, 2]])
    a = Predictions(t, t, keys, tmp_path / "a")
    check_paired(a, Predictions(t, t + 1, keys.copy(), tmp_path / "b"))  # same exposures
    with pytest.raises(ComparisonError, match="5 estimates"):
        check_paired(a, Predictions(t[:4], t[:4], None, tmp_path / "b"))
    with pytest.raises(ComparisonError, match="differs at 1 of 5"):
        check_paired(a, Predictions(np.r_[t[:4], 0.0], t, None, tmp_path / "b"))
    other = keys.copy()
    other[0, 0] = 2
    with pytest.raises(ComparisonError, match="seed/batch differ"):
        check_paired(a, Predictions(t, t, other, tmp_path / "b"))


def test_cli_prints_writes_json_and_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t = _truth(600)
    err = np.random.default_rng(9).normal(0.0, 40.0, t.size)
    for name, scale in (("base", 1.0), ("cand", 0.8)):
        (tmp_path / name).mkdir()
        _write(tmp_path / name / "predictions.npz", true_nm=t, pred_nm=t + scale * err)
    out = tmp_path / "cmp"
    argv = ["compare", str(tmp_path / "base"), str(tmp_path / "cand"), "--out", str(out)]
    assert main([*argv, "--resamples", "300"]) == 0
    printed = capsys.readouterr().out
    assert "candidate - baseline RMSE" in printed and "600 estimates" in printed
    report = json.loads((out / "compare.json").read_text())
    assert report["rmse_difference_nm"] == pytest.approx(-0.2 * report["baseline"]["rmse_nm"])
    assert report["ci_nm"][1] < 0.0 and report["n_resamples"] == 300
    # the truth reaches beyond 700 nm, so the sign-error fraction is defined
    assert isinstance(report["baseline_sign_error_fraction"], float)
    assert (
        len(report["rmse_by_focus"]["edges_nm"]) == len(report["rmse_by_focus"]["baseline_nm"]) + 1
    )
    assert (out / "compare.png").stat().st_size > 0


def test_cli_undefined_sign_errors_are_null(tmp_path: Path) -> None:
    t = np.linspace(-300.0, 300.0, 200)  # nothing beyond 700 nm
    _write(tmp_path / "a.npz", true_nm=t, pred_nm=t + 5.0)
    _write(tmp_path / "b.npz", true_nm=t, pred_nm=t - 4.0)
    out = tmp_path / "cmp"
    assert (
        main(["compare", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(out)]) == 0
    )
    report = json.loads((out / "compare.json").read_text())
    assert report["baseline_sign_error_fraction"] is None


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--resamples", "5"], "--resamples must be"),
        (["--confidence", "nan"], "--confidence must be"),
        (["--seed", "-1"], "--seed must be"),
    ],
)
def test_cli_bad_flags_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], match: str
) -> None:
    t = _truth(50)
    a = _write(tmp_path / "a.npz", true_nm=t, pred_nm=t)
    out = tmp_path / "cmp"
    assert main(["compare", str(a), str(a), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err
    assert not out.exists()


def test_cli_refuses_reports_of_different_exposures_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _write(tmp_path / "a.npz", true_nm=_truth(50, 1), pred_nm=_truth(50, 1))
    b = _write(tmp_path / "b.npz", true_nm=_truth(50, 2), pred_nm=_truth(50, 2))
    out = tmp_path / "cmp"
    assert main(["compare", str(a), str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "not of the same exposures" in err and "\n" not in err
    assert not out.exists()
    assert main(["compare", str(a), str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "candidate:" in capsys.readouterr().err
