"""Learning tests of GCBC, GCIQL, CRL and HIQL: on the small generated pointmaze-medium dataset
(tests/conftest.py: 100 episodes x 500 steps) with tiny networks, the trained policy beats the
untrained one (the same run's step-0 evaluation) in the real env by a calibrated margin.

Margins (0.1-0.15 overall success) demand a clear gain over the same run's step-0 evaluation; the
four tests pass in about 90 s here (`pytest tests/test_learning_core.py --durations=5`).
"""

import json

import pytest

from hiqc.registry import resolve
from hiqc.train import train

from conftest import POINTMAZE, TINY

CASES = {
    # method: (gradient steps, extra overrides, required gain in overall success over the untrained policy)
    "gcbc": (4000, {}, 0.15),
    "gciql": (10000, {}, 0.1),
    # At the paper's pointmaze alpha (0.03) CRL's contrastive critic is too weak after a minute's
    # training to steer the actor; a stronger BC term (antmaze's 0.3) and a 64-d latent learn in time.
    "crl": (4000, {"latent_dim": 64, "alpha": 0.3}, 0.1),
    "hiql": (6000, {"lr": 1e-3}, 0.15),
}


def untrained_and_trained(method, steps, overrides, arrays, out_dir):
    every = {"log_every": steps, "eval_every": steps, "checkpoint_every": steps}
    config = resolve(method, POINTMAZE, {**TINY, **every, **overrides, "steps": steps, "eval_at_start": True})
    trained = train(config, out_dir, arrays=arrays, progress=False)["overall"]
    lines = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    untrained = next(line["overall"] for line in lines if line["kind"] == "eval" and line["step"] == 0)
    return untrained, trained


@pytest.mark.slow
@pytest.mark.parametrize("method", list(CASES))
def test_trained_policy_beats_untrained_in_the_real_env(method, pointmaze_arrays, tmp_path):
    steps, overrides, margin = CASES[method]
    untrained, trained = untrained_and_trained(method, steps, overrides, pointmaze_arrays, tmp_path)
    assert trained >= untrained + margin, f"{method}: trained {trained:.2f} vs untrained {untrained:.2f} (margin {margin})"
