"""The on-device sampler against a brute-force numpy reference on small synthetic trajectories.

Observations encode their own row and trajectory ([row, trajectory]), so every gathered state tells
which row it came from, and each property is checked sample by sample or against exact distributions.
"""

import jax
import numpy as np
import pytest

from hiqc.data.dataset import read_npz, to_device, trajectory_ends
from hiqc.data.sampler import GoalMix, SamplerConfig, geometric_offsets, goal_window, sample_batch, trajectory_goals
from hiqc.errors import HiqcError

EPISODE_ROWS = (6, 9, 14, 30)


def synthetic_arrays():
    """Trajectories of the given row counts, back to back; raw terminal on each episode's last row."""
    rows = sum(EPISODE_ROWS)
    traj = np.repeat(np.arange(len(EPISODE_ROWS)), EPISODE_ROWS)
    terminals = np.zeros(rows, bool)
    terminals[np.cumsum(EPISODE_ROWS) - 1] = True
    observations = np.stack([np.arange(rows), traj], 1).astype(np.float32)
    actions = np.stack([np.arange(rows), -np.arange(rows)], 1).astype(np.float32) / 100.0
    return {"observations": observations, "actions": actions, "terminals": terminals}, traj


def reference_ends(terminals):
    """e(i) by walking forward: the row before each episode's last row (compact layout)."""
    ends = np.empty(len(terminals), int)
    for i in range(len(terminals)):
        j = i
        while not terminals[j]:
            j += 1
        ends[i] = max(j - 1, i)  # the final state s_L maps to itself; it is never sampled
    return ends


def rows_of(states):
    return np.asarray(states[..., 0]).round().astype(int)


def test_trajectory_ends_match_reference():
    arrays, _ = synthetic_arrays()
    np.testing.assert_array_equal(trajectory_ends(arrays["terminals"]), reference_ends(arrays["terminals"]))


def draw(config, arrays, horizon=0, narrow=False, seed=0):
    data = to_device(arrays, horizon, narrow)
    batch = jax.jit(sample_batch, static_argnums=2)(jax.random.PRNGKey(seed), data, config)
    return data, {k: np.asarray(v) for k, v in batch.items()}


def test_no_sample_crosses_a_trajectory_boundary():
    arrays, traj = synthetic_arrays()
    ends = reference_ends(arrays["terminals"])
    config = SamplerConfig(
        batch_size=20_000,
        discount=0.9,
        value_goals=GoalMix(0.2, 0.5, 0.3, True),
        actor_goals=GoalMix(0.0, 1.0, 0.0, False),
        subgoal_steps=4,
        value_window=5,
        chunk_size=3,
    )
    _, batch = draw(config, arrays, horizon=3)
    i = rows_of(batch["observations"])
    e = ends[i]
    assert (i + 3 <= e).all() and not arrays["terminals"][i].any()
    for key in (
        "next_observations",
        "window_observations",
        "chunk_observations",
        "low_actor_goals",
        "high_actor_targets",
    ):
        assert (traj[rows_of(batch[key])] == traj[i]).all(), key
    # Chunks: a_i .. a_{i+2} in time order, the 3-step next state s_{i+3}.
    chunk = batch["action_chunks"].reshape(-1, 3, 2)
    np.testing.assert_allclose(chunk[..., 0] * 100, i[:, None] + np.arange(3), atol=1e-4)
    np.testing.assert_array_equal(rows_of(batch["chunk_observations"]), i + 3)
    assert (batch["chunk_valids"] == 1).all()
    np.testing.assert_array_equal(rows_of(batch["next_observations"]), i + 1)
    # HIQL subgoals: w = min(i + c, e(i)); the high-level target clipped at its (future) goal.
    np.testing.assert_array_equal(rows_of(batch["low_actor_goals"]), np.minimum(i + 4, e))
    high_goal = rows_of(batch["high_actor_goals"])
    assert ((high_goal > i) & (high_goal <= e)).all()
    np.testing.assert_array_equal(rows_of(batch["high_actor_targets"]), np.minimum(i + 4, high_goal))


def reference_window(i, j, e, horizon):
    """decisions: window clipped at goal and trajectory end, written out case by case."""
    if 0 <= j - i < min(horizon, e - i):
        return j - i, 1.0
    n = min(horizon, e - i)
    return n, float(j == i + n and n < horizon)


def test_windows_match_reference_rule():
    arrays, _ = synthetic_arrays()
    ends = reference_ends(arrays["terminals"])
    config = SamplerConfig(
        batch_size=5000, discount=0.8, value_goals=GoalMix(0.2, 0.5, 0.3, True), value_window=6, chunk_size=2
    )
    _, batch = draw(config, arrays, horizon=2, seed=3)
    i, j = rows_of(batch["observations"]), rows_of(batch["value_goals"])
    for name, horizon in (("window", 6), ("chunk", 2)):
        expected = np.array([reference_window(a, b, ends[a], horizon) for a, b in zip(i, j)])
        np.testing.assert_array_equal(batch[f"{name}_steps"], expected[:, 0], err_msg=name)
        np.testing.assert_array_equal(batch[f"{name}_successes"], expected[:, 1], err_msg=name)
    np.testing.assert_array_equal(rows_of(batch["window_observations"]), i + batch["window_steps"])
    # One-step success is row identity; reward -1 elsewhere, mask 0 at the goal.
    np.testing.assert_array_equal(batch["successes"], (i == j).astype(np.float32))
    np.testing.assert_array_equal(batch["rewards"], batch["successes"] - 1)
    np.testing.assert_array_equal(batch["masks"], 1 - batch["successes"])


def test_truncated_window_is_not_a_success():
    # Row 10 of a trajectory ending at e = 12, goal in another trajectory: n = 2, no success.
    steps, success = goal_window(np.array([10, 10, 10]), np.array([40, 12, 11]), np.array([12, 12, 12]), 5)
    np.testing.assert_array_equal(np.asarray(steps), [2, 2, 1])
    np.testing.assert_array_equal(np.asarray(success), [0.0, 1.0, 1.0])


def exact_goal_distribution(start_rows, goal_rows, ends, mix, discount, n_rows):
    """P(goal row = j | start row = i) in closed form for every (i, j), averaged over uniform starts."""
    probs = np.zeros((len(start_rows), n_rows))
    for a, i in enumerate(start_rows):
        e = ends[i]
        probs[a, i] += mix.p_cur
        probs[a, goal_rows] += mix.p_rand / len(goal_rows)
        traj = np.zeros(n_rows)
        if mix.geometric:
            for j in range(i + 1, e):
                traj[j] = discount ** (j - i - 1) * (1 - discount)
            traj[e] += discount ** (e - i - 1) if e > i else 1.0
        elif e == i + 1 or e == i:
            traj[e] = 1.0
        else:  # round(e - u * span): interior rows get 1/span, the two endpoints half of that
            span = e - i - 1
            traj[i + 1 : e + 1] = 1.0 / span
            traj[i + 1] = traj[e] = 0.5 / span
        probs[a] += mix.p_traj * traj
    return probs


@pytest.mark.parametrize("geometric", [True, False])
def test_goal_mixture_matches_exact_distribution(geometric):
    arrays, _ = synthetic_arrays()
    ends = reference_ends(arrays["terminals"])
    mix = GoalMix(0.2, 0.5, 0.3, geometric)
    config = SamplerConfig(batch_size=200_000, discount=0.8, value_goals=mix)
    data, batch = draw(config, arrays, seed=1)
    i, j = rows_of(batch["observations"]), rows_of(batch["value_goals"])
    starts, goals = np.asarray(data.start_rows), np.asarray(data.goal_rows)
    exact = exact_goal_distribution(starts, goals, ends, mix, 0.8, len(ends))
    # Joint distribution over (start, goal): total variation against the closed form.
    empirical = np.zeros_like(exact)
    np.add.at(empirical, (np.searchsorted(starts, i), j), 1.0 / len(i))
    expected = exact / len(starts)
    # The sampling noise of that distance: the same statistic for a numpy draw from the exact law.
    reference = np.random.default_rng(0).multinomial(len(i), expected.ravel()).reshape(expected.shape) / len(i)
    noise = 0.5 * np.abs(reference - expected).sum()
    assert 0.5 * np.abs(empirical - expected).sum() < 1.2 * noise + 0.005
    # The goal is the start row itself: p_cur, plus the future goal of a row that is its trajectory's
    # end (i = e(i)), plus a random goal that happens to be the row.
    at_end = (ends[starts] == starts).mean()
    assert abs((i == j).mean() - (0.2 + 0.5 * at_end + 0.3 / len(goals))) < 0.005


def test_geometric_mean_offset():
    # One long trajectory so clipping at e(i) rarely matters: the mean offset is 1/(1-discount).
    rows = 5001
    terminals = np.zeros(rows, bool)
    terminals[-1] = True
    arrays = {
        "observations": np.stack([np.arange(rows), np.zeros(rows)], 1).astype(np.float32),
        "actions": np.zeros((rows, 1), np.float32),
        "terminals": terminals,
    }
    config = SamplerConfig(batch_size=100_000, discount=0.95, value_goals=GoalMix(0.0, 1.0, 0.0, True))
    _, batch = draw(config, arrays, seed=2)
    i, j = rows_of(batch["observations"]), rows_of(batch["value_goals"])
    far = i < rows - 400  # clipping chance below 0.95**398 there
    assert abs((j - i)[far].mean() - 20.0) < 0.3
    assert ((j - i)[far] >= 1).all()  # strictly in the future (only the end row maps to itself)


def test_geometric_offset_of_u_zero_is_one_and_large_offsets_stop_at_the_trajectory_end():
    # u = 0 is log(0) = -inf in the inverse CDF on u; on 1 - u it is the smallest offset.
    offsets = np.asarray(geometric_offsets(np.array([0.0, 0.5, 1.0 - 2.0**-24], np.float32), 0.99))
    assert offsets[0] == 1.0 and np.isfinite(offsets).all() and offsets[2] > 1000
    rows, ends = np.array([10, 10], np.int32), np.array([12, 5_000_000], np.int32)
    for seed in range(3):
        goals = np.asarray(trajectory_goals(jax.random.key(seed), rows, ends, True, 0.999999))
        assert (goals > rows).all() and (goals <= ends).all()


FIVE_MILLION = 5_000_000
LONG_EPISODE = 1000


@pytest.fixture(scope="module")
def five_million_rows():
    """5M rows in 5,000 episodes of 1,000; observations hold their row (exact in float32 below 2^24)."""
    terminals = np.zeros(FIVE_MILLION, bool)
    terminals[LONG_EPISODE - 1 :: LONG_EPISODE] = True
    rows = np.arange(FIVE_MILLION, dtype=np.float32)[:, None]
    return to_device({"observations": rows, "actions": np.zeros((FIVE_MILLION, 1), np.float32), "terminals": terminals})


@pytest.mark.parametrize("geometric", [False, True])
def test_future_goals_are_exact_at_five_million_rows(five_million_rows, geometric):
    config = SamplerConfig(batch_size=200_000, discount=0.99, value_goals=GoalMix(0.0, 1.0, 0.0, geometric))
    batch = jax.jit(sample_batch, static_argnums=2)(jax.random.key(3), five_million_rows, config)
    i = np.asarray(batch["observations"][:, 0]).astype(np.int64)
    j = np.asarray(batch["value_goals"][:, 0]).astype(np.int64)
    end = (i // LONG_EPISODE + 1) * LONG_EPISODE - 2  # e(i): the row before the episode's last row
    own_end = i == end
    assert (i > 4_000_000).any()  # where float32 rounding of row indices showed (docs/test_calibration.md)
    assert ((j >= i + 1) | own_end).all() and (j <= end).all() and (j[own_end] == i[own_end]).all()


def test_uniform_future_goals_equal_the_exact_rule_at_five_million_rows():
    # Rows near 5M, where float32 row indices are 0.5 apart: the goals must still be
    # e - round(u * (e - min(i + 1, e))), recomputed here in float64 from the same uniform draws. Only
    # the offset (under 1,000) goes through float32, so the two may differ only where u * span is within
    # float32 rounding of a tie x.5 (XLA may fuse the product differently from numpy).
    key = jax.random.key(4)
    rows = np.asarray(jax.random.randint(jax.random.key(5), (300_000,), 4_000_000, FIVE_MILLION), np.int64)
    ends = (rows // LONG_EPISODE + 1) * LONG_EPISODE - 2
    goals = np.asarray(trajectory_goals(key, rows.astype(np.int32), ends.astype(np.int32), False, 0.99))
    scaled = np.asarray(jax.random.uniform(key, rows.shape), np.float64) * (ends - np.minimum(rows + 1, ends))
    exact = ends - np.round(scaled).astype(np.int64)
    near_tie = np.abs(scaled - np.floor(scaled) - 0.5) < 1e-3
    assert (goals[~near_tie] == exact[~near_tie]).all()
    assert (np.abs(goals - exact) <= 1).all() and (goals >= np.minimum(rows + 1, ends)).all() and (goals <= ends).all()


def test_narrowed_goal_rows_and_clipped_actions():
    arrays, _ = synthetic_arrays()
    arrays["actions"][:] = 1.0
    config = SamplerConfig(batch_size=4000, discount=0.9, value_goals=GoalMix(0.0, 0.0, 1.0, False), clip_actions=True)
    data, batch = draw(config, arrays, horizon=4, narrow=True)
    assert set(rows_of(batch["value_goals"])) <= set(np.asarray(data.start_rows))
    assert batch["actions"].max() == np.float32(1 - 1e-5)


def test_chunk_longer_than_shortest_trajectory_is_one_line_error():
    arrays, _ = synthetic_arrays()
    with pytest.raises(HiqcError, match="shortest trajectory"):
        to_device(arrays, start_horizon=5)  # the 6-row episode allows at most 4


@pytest.mark.parametrize(
    "contents, message",
    [
        ({"observations": np.zeros((4, 2), np.float32)}, "missing key"),
        ({"observations": np.zeros((0, 2)), "actions": np.zeros((0, 2)), "terminals": np.zeros(0, bool)}, "empty"),
        (
            {"observations": np.zeros((4, 2)), "actions": np.zeros((3, 2)), "terminals": np.array([0, 0, 0, 1], bool)},
            "same number of rows",
        ),
        (
            {"observations": np.zeros((4, 2)), "actions": np.zeros((4, 2)), "terminals": np.zeros(4, bool)},
            "last row must be a terminal",
        ),
    ],
)
def test_bad_dataset_files_are_one_line_errors(tmp_path, contents, message):
    path = tmp_path / "bad.npz"
    np.savez(path, **contents)
    with pytest.raises(HiqcError, match=message) as err:
        read_npz(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_corrupt_npz_is_one_line_error(tmp_path):
    path = tmp_path / "corrupt.npz"
    path.write_bytes(b"PK\x03\x04 this is not a zip file")
    with pytest.raises(HiqcError, match="not a readable"):
        read_npz(path)


def test_one_step_methods_start_from_every_valid_row():
    arrays, _ = synthetic_arrays()
    valid = np.nonzero(~arrays["terminals"])[0]
    np.testing.assert_array_equal(np.asarray(to_device(arrays).start_rows), valid)  # e(i) rows included
    ends = reference_ends(arrays["terminals"])
    narrowed = np.asarray(to_device(arrays, start_horizon=3).start_rows)
    np.testing.assert_array_equal(narrowed, valid[valid + 3 <= ends[valid]])
