"""``sim-bench generate | ramp | bench``: bad input, real small runs, benchmark JSON."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import one_line_error

from service.fitsread import read_frame_file, split_directory
from sim_bench.arguments import resolve_scenario, sampling_factor
from sim_bench.benchmark import QUICK, BenchConfig, run_benchmark
from sim_bench.cli import main
from sim_bench.dataset import DatasetPlan, generate_dataset
from sim_bench.execution import ExecutionConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_sim_dataset import FakeScenario, contents, fake_batch

BAD_GENERATE = [
    (["--scenario", "S9"], "--scenario"),
    (["--scenario", "S4", "--magnitude", "-1"], "--magnitude"),
    (["--scenario", "S4", "--sampling", "0"], "--sampling"),
    (["--scenario", "S4", "--sampling", "200"], "--sampling"),
    (["--scenario", "S4", "--sampling", "0.02"], "--sampling"),
    (["--scenario", "S4", "--sampling", "1/0"], "--sampling"),
    (["--scenario", "S4", "--sampling", "one third"], "--sampling"),
    (["--scenario", "S4", "--exposures", "0"], "--exposures"),
    (["--scenario", "S4", "--workers", "0"], "--workers"),
    (["--scenario", "S4", "--seed", "-3"], "--seed"),
    (["--scenario", "S4", "--sodium-range-km", "92", "88"], "--sodium-range-km"),
    (["--scenario", "S4", "--sodium-range-km", "10", "92"], "--sodium-range-km"),
    (["--scenario", "S4", "--sodium-range-km", "nan", "92"], "--sodium-range-km"),
    (["--scenario", "S4", "--diversity-range-nm", "230", "130"], "--diversity-range-nm"),
    (["--scenario", "S4", "--diversity-range-nm", "0", "130"], "--diversity-range-nm"),
    (["--scenario", "S4", "--diversity-range-nm", "nan", "130"], "--diversity-range-nm"),
    (["--scenario", "S4", "--diversity-range-nm", "100", "5000"], "--diversity-range-nm"),
]
BAD_RAMP = [
    (["--preset", "T9"], "--preset"),
    (["--preset", "T1", "--step-nm", "-5"], "--step-nm"),
    (["--preset", "T1", "--step-nm", "0"], "--step-nm"),  # not a ZeroDivisionError
    (["--preset", "T1", "--magnitude", "-2"], "--magnitude"),
    (["--preset", "T1", "--step-nm", "1e-9"], "--step-nm"),
    (["--preset", "T1", "--step-nm", "0.06"], "--step-nm"),
    (["--preset", "T1", "--step-nm", "nan"], "--step-nm"),
    (["--preset", "T1", "--step-nm", "inf"], "--step-nm"),
    (["--preset", "T1", "--magnitude", "nan"], "--magnitude"),
]


@pytest.mark.parametrize(("argv", "flag"), BAD_GENERATE)
def test_generate_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], flag: str
) -> None:
    out = tmp_path / "out"
    assert main(["generate", *argv, "--out", str(out)]) == 2
    assert flag in one_line_error(capsys)
    assert not out.exists()


@pytest.mark.parametrize(("argv", "flag"), BAD_RAMP)
def test_ramp_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], flag: str
) -> None:
    out = tmp_path / "out"
    assert main(["ramp", *argv, "--out", str(out)]) == 2
    assert flag in one_line_error(capsys)
    assert not out.exists()


def test_sampling_takes_an_exact_fraction() -> None:
    # 1/3 is the paper's camera (S3/S4); 0.333 is a coarser one with 4 sub-pixels
    exact = resolve_scenario("S5", sampling=sampling_factor("1/3")).camera
    s4 = resolve_scenario("S4").camera
    assert exact.pixel_arcsec == pytest.approx(s4.pixel_arcsec, rel=1e-12)
    near = resolve_scenario("S5", sampling=sampling_factor("0.333")).camera
    assert near.pixel_arcsec / s4.pixel_arcsec == pytest.approx(1 / 0.999, rel=1e-9)


def test_unusable_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out in (a_file, a_file / "sub", Path("/proc/focusloop-test")):
        assert main(["generate", "--scenario", "S4", "--exposures", "1", "--out", str(out)]) == 2
        assert "--out" in one_line_error(capsys)
        assert main(["ramp", "--preset", "T1", "--out", str(out)]) == 2
        assert "--out" in one_line_error(capsys)
    assert a_file.read_text() == "x"


def test_bench_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--steps", "1"]) == 2
    assert "--steps" in one_line_error(capsys)


def test_bench_help_gives_the_configs_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    # --help writes the defaults out rather than import the simulator to read them
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("steps", "repeats"):
        default = BenchConfig.model_fields[flag].default
        option_help = text.split(f"--{flag} {flag.upper()} ")[-1][:80]
        assert f"(default {default}; --quick: {QUICK[flag]})" in option_help


def test_exit_code_in_a_real_process(tmp_path: Path) -> None:
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sim_bench.cli", "generate", "--scenario", "S9", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--scenario" in lines[0] and "S4" in lines[0]
    assert not out.exists()


def test_ramp_cli_writes_replayable_ramp(tmp_path: Path) -> None:
    out = tmp_path / "ramp"
    argv = ["ramp", "--preset", "T1", "--step-nm", "300", "--seed", "5", "--quiet"]
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0
    bgs, objs = split_directory(out)
    assert [b.path.name for b in bgs] == ["00_background.fits"]
    assert [o.header.focus_nm for o in objs] == [-300.0, 0.0, 300.0]
    assert all(o.n_frames == 30 and o.header.band == "K" for o in objs)
    assert [int(o.table["STEP"][0]) for o in objs] == [0, 1, 2]
    # Defocus spreads the light: the in-focus step has the brightest peak.
    peaks = [float(np.mean(o.data.reshape(30, -1).max(axis=1))) for o in objs]
    assert peaks[1] > peaks[0] and peaks[1] > peaks[2]
    before = contents(out)
    (out / objs[1].path.name).unlink()
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0
    assert contents(out) == before
    assert main([*argv[:-3], "--seed", "6", "--out", str(out)]) == 2


def test_generate_small_real_dataset(tmp_path: Path) -> None:
    config = resolve_scenario("S4")
    small = config.model_validate({**config.model_dump(), "pupil_px": 80, "steps_per_batch": 50})
    assert small.exposures_per_batch == 2
    plan = DatasetPlan(scenario=small, seed=3, n_exposures=3, exposures_per_batch=2)
    out = tmp_path / "ds"
    generate_dataset(plan, out, execution=ExecutionConfig(workers=1, in_process=True))
    bgs, objs = split_directory(out)
    assert len(bgs) == 1 and [o.n_frames for o in objs] == [2, 1]
    first = read_frame_file(out / "batch_00000.fits")
    assert first.data.dtype == np.uint16 and first.header.band == "H"
    assert first.header.pixscale_arcsec == pytest.approx(3 * 0.0156, rel=0.05)
    focus = np.concatenate([o.table["FOCUSNM"] for o in objs])
    assert np.all((focus > -1100) & (focus < 1150))


def test_sodium_range_widens_the_labels() -> None:
    """``--sodium-range-km 87.28 92.90``: labels over about -1500..+1500 nm, as drawn."""
    from service.sodium import sodium_focus_nm
    from sim_bench.exposure import simulate_batch

    cfg = resolve_scenario("S3", sodium_range_km=(87.28, 92.90))
    assert cfg.sodium_range_m == (87280.0, 92900.0)
    assert resolve_scenario("S3").sodium_range_m == (88000.0, 92000.0)
    small = cfg.model_copy(update={"residual": "none", "steps_per_batch": 400, "discard_steps": 0})
    t = simulate_batch(small, batch_index=0, seed=4).table
    assert np.all((t["SODIUMKM"] >= 87.28) & (t["SODIUMKM"] <= 92.90))
    assert t["SODIUMKM"].min() < 88.0 or t["SODIUMKM"].max() > 92.0  # 40 draws: some outside
    np.testing.assert_allclose(t["FOCUSNM"], sodium_focus_nm(t["SODIUMKM"] * 1e3))
    assert sodium_focus_nm(87280.0) == pytest.approx(1498, abs=2)
    assert sodium_focus_nm(92900.0) == pytest.approx(-1500, abs=2)


def test_generate_cli_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    argv = ["generate", "--scenario", "S1", "--exposures", "1", "--workers", "1", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    man = json.loads((out / "dataset.json").read_text())
    assert man["complete"] and man["scenario"]["name"] == "S1" and man["n_exposures"] == 1
    f = read_frame_file(out / "batch_00000.fits")
    assert f.n_frames == 1 and f.data.dtype.kind == "f"  # S1 is noiseless: float ADU
    assert main([*argv, "--seed", "1", "--out", str(out)]) == 2
    assert "seed" in capsys.readouterr().err


def _fake_override(config: Any, n_steps: int, pupil_px: int) -> FakeScenario:
    return FakeScenario(exposures_per_batch=max(1, n_steps // 10), frame_px=pupil_px // 8)


def fake_step_timer(config: FakeScenario, n_exposures: int, seed: int) -> list[float]:
    return [1e-3 * config.frame_px] * n_exposures


def test_benchmark_result_keys() -> None:
    bench = BenchConfig(steps=20, timed_exposures=2, repeats=1, samplings_px=(16, 32), workers=2)
    result = run_benchmark(
        bench,
        scenario_config=FakeScenario(),
        override=_fake_override,
        batch_fn=fake_batch,
        step_timer=fake_step_timer,
    )
    json.dumps(result)
    for key in ("closed_loop_steps_per_s_one_core", "exposures_per_s_one_core", "cores"):
        assert key in result
    assert result["exposures_per_s_all_cores"] > 0 and result["batch_exposures"] == 2
    assert [r["n_px"] for r in result["pupil_scaling"]] == [16, 32]
    # each row times its own sampling: the fake timer charges 1 ms per frame pixel,
    # and the fake scenario's frame is pupil_px / 8 across (2 and 4 px)
    assert [r["step_s"] for r in result["pupil_scaling"]] == pytest.approx([2e-3, 4e-3])
    # Relative to the 160 px default when present, else absent: here no 160 px row.
    assert result["closed_loop_steps_per_s_one_core"] is None
    assert all(r["relative_cost"] is None for r in result["pupil_scaling"])


@pytest.mark.slow
def test_bench_quick_prints_json() -> None:
    cmd = [sys.executable, "-m", "sim_bench.cli", "bench", "--quick"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for key in ("closed_loop_steps_per_s_one_core", "exposures_per_s_all_cores", "pupil_scaling"):
        assert key in result
    assert [r["n_px"] for r in result["pupil_scaling"]] == [80, 160, 320]


@pytest.mark.slow
def test_generate_cli_sigkill_then_resume_is_bit_identical(tmp_path: Path) -> None:
    ref, out = tmp_path / "ref", tmp_path / "killed"
    argv = ["generate", "--scenario", "S4", "--exposures", "250", "--seed", "9", "--quiet"]
    assert main([*argv, "--workers", "2", "--out", str(ref)]) == 0
    cmd = [sys.executable, "-m", "sim_bench.cli", *argv, "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        while not (out / "batch_00000.fits").exists():
            assert proc.poll() is None
            time.sleep(0.05)
        proc.kill()
    finally:
        proc.wait()
    assert not (out / "batch_00002.fits").exists()
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0
    assert contents(out) == contents(ref)


def test_a_fixed_diversity_lo_equal_hi_gives_frames_of_that_diversity() -> None:
    """``--diversity-range-nm 150 150``: a bench whose diversity is simply 150 nm."""
    from sim_bench.exposure import simulate_batch

    cfg = resolve_scenario("S3", diversity_range_nm=(150.0, 150.0))
    small = cfg.model_copy(update={"residual": "none", "steps_per_batch": 50, "discard_steps": 0})
    batch = simulate_batch(small, batch_index=0, seed=4)
    np.testing.assert_array_equal(batch.table["DIVERSNM"], np.full(5, 150.0))
    # no residual: the exposure's coefficient of the diversity mode is the diversity alone
    np.testing.assert_allclose(batch.table["ASTIGNM"], 150.0, atol=1e-6)
    # the very frames of a camera whose diversity is 150 nm (the draw has its own stream)
    camera = small.camera.model_copy(update={"diversity_nm": 150.0})
    plain = small.model_copy(update={"diversity_range_nm": None, "camera": camera})
    np.testing.assert_array_equal(batch.frames, simulate_batch(plain, batch_index=0, seed=4).frames)


def test_generate_fixed_diversity_and_the_refusal_names_the_differing_fields(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    argv = ["generate", "--scenario", "S1", "--exposures", "1", "--workers", "1", "--quiet"]
    fixed = ["--diversity-range-nm", "150", "150"]
    assert main([*argv, *fixed, "--out", str(out)]) == 0
    scenario = json.loads((out / "dataset.json").read_text())["scenario"]
    assert scenario["diversity_range_nm"] == [150.0, 150.0]
    assert read_frame_file(out / "batch_00000.fits").table["DIVERSNM"].tolist() == [150.0]
    capsys.readouterr()
    assert main([*argv, *fixed, "--magnitude", "14", "--out", str(out)]) == 2
    line = one_line_error(capsys)
    assert "scenario.camera.magnitude differs from dataset.json: 13.0 there, 14.0 now" in line
    assert "--overwrite" in line
    assert main([*argv, "--magnitude", "14", "--sampling", "1/2", "--out", str(out)]) == 2
    line = one_line_error(capsys)
    fields = "scenario.camera.magnitude, scenario.camera.sampling_nyquist, "
    assert fields + "scenario.diversity_range_nm differ from dataset.json" in line, line
    # one range alone gets both values (the retraining audit saw neither), as a number does
    assert main([*argv, "--diversity-range-nm", "150", "250", "--out", str(out)]) == 2
    line = one_line_error(capsys)
    want = "scenario.diversity_range_nm differs from dataset.json: [150.0, 150.0] there, "
    assert want + "[150.0, 250.0] now" in line, line
