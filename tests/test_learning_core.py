"""Learning tests of GCBC, GCIQL, CRL and HIQL: on the small generated pointmaze-medium dataset
(tests/conftest.py: 100 episodes x 500 steps) with tiny networks, the trained policy beats the
untrained one (the same run's step-0 evaluation) in the real env by a calibrated margin.

Calibration: TINY overrides plus each case's, 4 episodes per task, success averaged over the five
tasks; each seed trained alone with hiqc.train.train exactly as the test does
(conftest.untrained_and_trained with {**overrides, "seed": seed}), on an identically generated
dataset; CPU, jax 0.10:

    method  steps  overrides                 untrained (seeds 0/1/2)  trained (seeds 0/1/2)  smallest gain  margin
    gcbc     2000  -                         0.00 / 0.10 / 0.00       0.25 / 0.45 / 0.30     0.25           0.10
    gciql   10000  -                         0.00 / 0.10 / 0.00       0.25 / 0.20 / 0.20     0.10           0.10
    crl      2000  latent_dim 64, alpha 0.3, 0.00 / 0.10 / 0.00       0.40 / 0.25 / 0.30     0.15           0.10
                  lr 1e-3
    hiql     4000  lr 1e-3                   0.00 / 0.00 / 0.00       0.20 / 0.20 / 0.20     0.20           0.10

A margin of 0.1 is two episodes more than the untrained policy's; gciql's is its smallest gain seen,
the others have slack. The tests run seed 0 alone. Shorter budgets than these learned too little to
tell apart from seed noise: gciql after 5000 steps (0.00 / 0.00 / 0.00, also 0.10 / 0.05 / 0.00 at
lr 1e-3), hiql after 3000 (0.15 / 0.40 / 0.30). CRL at the paper's lr is as noisy: 0.15 / 0.40 / 0.30
after 2000 steps, 0.20 / 0.25 / 0.05 after 3000.

What the budget (under a minute per test on 2 CPU cores) allows, and why the overrides (the figures
below are from seeds 0/1/2 trained together):

- GCIQL at its pointmaze alpha (0.003) is nearly pure Q ascent, so its success measures the critic;
  the bootstrapped values need ~10^4 steps (0.35 / 0.05 / 0.05 after 8000).
- CRL at its pointmaze alpha (0.03) does not learn in the budget: 0.00-0.20 up to 10^4 steps and
  0.00 / 0.25 / 0.50 after 2 x 10^4 (latent 64); its contrastive critic separates future from random
  goals slowly with tiny networks (categorical accuracy 3.6% over 256 goals after 2 x 10^4 steps).
  With alpha 0.3 the BC term carries part of the learning, yet the critic still steers: with its
  labels inverted (a critic that prefers other rows' goals) the same runs end at 0.00 / 0.00 / 0.00
  (2000 steps at lr 1e-3, as the test trains; also at 4000 steps at the paper's lr).
  latent_dim 64 instead of 512 keeps the B x B logit matrix cheap.
- HIQL also learns at the paper's lr 3e-4, more slowly: 0.35 / 0.55 / 0.20 after 10^4 steps.
"""

import pytest
from conftest import untrained_and_trained

CASES = {
    # method: (gradient steps, extra overrides, required gain in overall success over the untrained policy)
    "gcbc": (2000, {}, 0.1),
    "gciql": (10000, {}, 0.1),
    # At the paper's pointmaze alpha (0.03) CRL does not learn in the budget (see above).
    "crl": (2000, {"latent_dim": 64, "alpha": 0.3, "lr": 1e-3}, 0.1),
    "hiql": (4000, {"lr": 1e-3}, 0.1),
}


@pytest.mark.slow
@pytest.mark.parametrize("method", list(CASES))
def test_trained_policy_beats_untrained_in_the_real_env(method, pointmaze_arrays, tmp_path):
    steps, overrides, margin = CASES[method]
    untrained, trained = untrained_and_trained(method, steps, overrides, pointmaze_arrays, tmp_path)
    assert trained >= untrained + margin, (
        f"{method}: trained {trained:.2f} vs untrained {untrained:.2f} (margin {margin})"
    )
