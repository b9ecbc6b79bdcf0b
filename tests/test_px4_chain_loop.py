"""The px4 profile's chain in process (benchmarks/realistic_loop.py --profile px4: the stub's PX4
v1.16 SIH response, the commander's px4 response file, 50 ms each way): the mission's stiffer
formation (weight 8) holds the followers closer than weight 1 (docs/flying.md, "The px4 chain's
error"); the file's estimator holds it closer than the latest velocity sample; and the loop's
along/cross-track split of the error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from benchutil import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
realistic_loop = load_benchmark("realistic_loop")

RESPONSE = ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml"
CHAIN = ROOT / "missions" / "square_chain.yaml"


def test_the_px4_chain_holds_its_followers_closer() -> None:
    # the square's start and its first corner (the error peaks some seconds after each)
    opt = realistic_loop.Options(seconds=30.0, profile="px4")
    stiff = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE), opt)  # (the mission's weight 8)
    assert realistic_loop.load(CHAIN, RESPONSE).controller["formation_weight"] == 8.0
    paper = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE, ["controller.formation_weight=1.0"]), opt)
    print(f"true 3-D RMS: formation weight 8 {stiff['rms3']:.4f} m, 1 {paper['rms3']:.4f} m")
    assert stiff["rms3"] < 0.7 * paper["rms3"]
    assert stiff["rms3"] < 0.02
    # the chain's far end no longer trails twice as far as its leader
    per = np.linalg.norm(stiff["rms_axis"][:, :2], axis=1)
    assert per[-1] < 1.5 * per[0]


def test_the_px4_files_estimator_holds_the_chain_closer_than_the_latest_sample() -> None:
    # the file's estimator (the period's mean velocity, d at 0.2 m/s per sqrt(s): what predicts the
    # real recordings' position best, benchmarks/px4_estimator_replay.py) against the latest
    # ODOMETRY sample with the estimator's defaults, the same model
    opt = realistic_loop.Options(seconds=30.0, profile="px4")
    sample = ["estimator.measurement=sample", "estimator.disturbance_std=0.1"]
    shipped = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE), opt)
    latest = realistic_loop.run(realistic_loop.load(CHAIN, RESPONSE, sample), opt)
    print(f"true 3-D RMS: the file's estimator {shipped['rms3']:.4f} m, "
          f"the latest sample {latest['rms3']:.4f} m")
    assert shipped["rms3"] < 0.85 * latest["rms3"]


def test_the_track_split_separates_along_from_across_and_corners_from_straights() -> None:
    ticks, n = 4, 1
    vref = np.tile([[[1.0, 0.0, 0.0]]], (ticks, n, 1))  # flying east
    aref = np.zeros((ticks, n, 3))
    aref[0, 0, 1] = 0.5  # the first tick turns
    e = np.tile([[[0.03, -0.04, 0.0]]], (ticks, n, 1))  # 3 cm ahead, 4 cm to the right
    out = realistic_loop.track_split(e, vref, aref)
    assert np.allclose(out["straight"]["along"], 0.03) and np.allclose(out["straight"]["cross"], 0.04)
    assert np.allclose(out["corner"]["horizontal"], 0.05)
    assert np.isclose(out["corner"]["ms_share"], 0.25) and np.isclose(out["straight"]["ms_share"], 0.75)
    assert np.isnan(out["rest"]["horizontal"]).all()
