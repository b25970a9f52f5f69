"""Learning tests of QC, DQC, HGCBC, HGCBCAC and HiQC: on the small generated pointmaze-medium dataset
(tests/conftest.py: 100 episodes x 500 steps) with tiny networks, the trained policy beats the
untrained one (the same run's step-0 evaluation) in the real env by a calibrated margin.

Calibration: TINY overrides plus each case's, 4 episodes per task, success averaged over the five
tasks; each seed trained alone with hiqc.train.train exactly as the test does
(conftest.untrained_and_trained with {**overrides, "seed": seed}), on an identically generated
dataset; CPU, jax 0.10 (qc: seeds trained together with hiqc.train.train_seeds, equal up to float
rounding):

    method    steps  overrides  untrained (seeds 0/1/2)  trained (seeds 0/1/2)  smallest gain  margin
    hiqc      2000   -          0.00 / 0.10 / 0.00       0.40 / 0.40 / 0.45     0.30           0.15
    hgcbcac   2000   lr 1e-3    0.00 / 0.00 / 0.00       0.40 / 0.30 / 0.20     0.20           0.10
    qc        4000   -          0.00 / 0.10 / 0.00       0.25 / 0.35 / 0.20     0.20           0.10
    dqc       4000   lr 1e-3    0.00 / 0.10 / 0.00       0.20 / 0.35 / 0.35     0.20           0.10
    hgcbc     2000   lr 1e-3    0.00 / 0.00 / 0.00       0.40 / 0.25 / 0.30     0.25           0.10

Each margin is about half the smallest gain seen, so a method that stops learning fails while seed
noise (one task flipping costs 0.2 / 4 per episode) does not. The tests run seed 0 alone. At the
paper's lr 3e-4 the same budgets learned too little to tell apart from seed noise (hgcbc after 2000
steps: 0.00 / 0.25 / 0.05; dqc after 4000: 0.05 / 0.10 / 0.30; hgcbcac after 2000: 0.20 / 0.30 /
0.10), and so did qc after 3000 steps (0.10 / 0.25 / 0.15), also at lr 1e-3 after 2000 (0.35 / 0.15
/ 0.15). lr 1e-3 is the budget's override, as HIQL's in test_learning_core.py.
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
