"""The agents' commands against a recorded reference (tests/agent_reference.py's scenarios,
tests/data/agent_inputs_reference.npz): how fast the local solve is changes no input.

The reference is of the conic called through CasADi's argument conversion (LocalProblem.conic)
and the slots, shifts and spheres formed plan by plan. The recorded states are the exact steps
of the commands flown: equal states, equal commands."""

from __future__ import annotations

from pathlib import Path

import agent_reference as ref
import numpy as np
import pytest

REFERENCE = Path(__file__).with_name("data") / "agent_inputs_reference.npz"
TOL = 1e-9  # m, rad-scale DQ components (hpipm's exit tolerances are 1e-8)


@pytest.mark.parametrize("scenario", sorted(ref.FAULTS))
def test_the_agents_fly_the_reference(scenario):
    want = np.load(REFERENCE)[scenario]
    got = ref.fly(ref.FAULTS[scenario])
    assert got.shape == want.shape == (ref.TICKS, ref.N, 8)
    for k in range(ref.TICKS):  # (the first tick that differs, if one does)
        np.testing.assert_allclose(got[k], want[k], rtol=0, atol=TOL, err_msg=f"tick {k + 1}")
