"""Which velocity the tick's estimator measures: the period's mean (commander.period_velocity) in
attitude mode, and in velocity mode when the mission's ``estimator.measurement`` asks for it (the
realistic response file does: docs/flying.md, "The realistic chain's error")."""

from __future__ import annotations

from pathlib import Path

from commander.dispatch import Dispatch
from commander.estimation import SwarmEstimator
from commander.mission import Mission, load_mission

ROOT = Path(__file__).resolve().parents[1]
CHAIN = ROOT / "missions" / "square_chain.yaml"


def dispatch(mission: Mission) -> Dispatch:
    return Dispatch(mission, {}, {}, None, SwarmEstimator.for_mission(mission), 0.5, lambda: None)  # type: ignore[arg-type]


def test_velocity_mode_measures_the_period_mean_when_asked() -> None:
    realistic = load_mission(CHAIN, ROOT / "missions" / "responses" / "stub-realistic.yaml")
    assert realistic.attitude is None
    assert dispatch(realistic).period_velocity is not None


def test_velocity_mode_measures_the_sample_by_default() -> None:
    px4 = load_mission(CHAIN, ROOT / "missions" / "responses" / "px4-sih-v1.16.yaml")
    assert px4.estimator.measurement is None and dispatch(px4).period_velocity is None
