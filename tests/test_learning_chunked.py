"""Learning tests of QC, DQC, HGCBC, HGCBCAC and HiQC: on the small generated pointmaze-medium dataset
(tests/conftest.py: 100 episodes x 500 steps) with tiny networks, the trained policy beats the
untrained one (the same run's step-0 evaluation) in the real env by a calibrated margin.

The budgets, overrides and margins below are calibrated on seeds 0-2; docs/test_calibration.md has
the measurements. Each margin is about half the smallest gain seen, so a method that stops learning
fails while seed noise does not. The tests run seed 0 alone.
"""

import pytest
from conftest import untrained_and_trained

CASES = {
    # method: (gradient steps, extra overrides, required gain in overall success over the untrained policy)
    "hiqc": (2000, {}, 0.15),
    "hgcbcac": (2000, {"lr": 1e-3}, 0.1),
    "qc": (4000, {}, 0.1),
    # DQC's goal-free policy improves only through best-of-N scoring by its critic, which needs longer.
    "dqc": (4000, {"lr": 1e-3}, 0.1),
    "hgcbc": (2000, {"lr": 1e-3}, 0.1),
}


@pytest.mark.slow
@pytest.mark.parametrize("method", list(CASES))
def test_trained_policy_beats_untrained_in_the_real_env(method, pointmaze_arrays, tmp_path):
    steps, overrides, margin = CASES[method]
    untrained, trained = untrained_and_trained(method, steps, overrides, pointmaze_arrays, tmp_path)
    assert trained >= untrained + margin, (
        f"{method}: trained {trained:.2f} vs untrained {untrained:.2f} (margin {margin})"
    )
