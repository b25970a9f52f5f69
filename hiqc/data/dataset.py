"""OGBench datasets as device-resident arrays with trajectory boundaries (compact layout).

A dataset file stores trajectories back to back; the raw `terminals` flag is 1 on the last row of each
episode (a time-out, never a goal). We keep every row (the *compact* layout of the reference trainers):

    row        s0  s1  s2  s3  s4 | s0  s1 ...
    raw term    0   0   0   0   1 |  0   0
    valid       1   1   1   1   0 |  1   1      (s4 has no real action and no successor)
    e(i)        3   3   3   3   - |  8   8      (last actionable row of the trajectory)

so the next observation of a valid row i is row i+1, and `e(i)` bounds every window and chunk.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from hiqc.errors import fail

REQUIRED_KEYS = ("observations", "actions", "terminals")


@flax.struct.dataclass
class Dataset:
    """One dataset split on the device. A pytree, so it can be passed into jitted functions.

    observations: [N, obs_dim] float32.
    actions:      [N, action_dim] float32.
    traj_end:     [N] int32, e(i): the last actionable row of row i's trajectory.
    start_rows:   [M] int32, the rows batches start from (valid rows, optionally narrowed so that a
                  chunk of `start_horizon` actions fits before e(i)).
    goal_rows:    [G] int32, the rows random goals are drawn from.
    """

    observations: jax.Array
    actions: jax.Array
    traj_end: jax.Array
    start_rows: jax.Array
    goal_rows: jax.Array

    @property
    def size(self) -> int:
        return self.observations.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]


def trajectory_ends(raw_terminals: np.ndarray) -> np.ndarray:
    """e(i) for every row, from raw terminals (1 on each episode's last row).

    In the compact layout the terminals are 1 on the last two rows of every episode, and e(i) is the
    first of those at or after i, i.e. the row of s_{L-1}. For the final state s_L itself (not valid),
    e(i) is s_L; it is never a start row or a goal.
    """
    raw = raw_terminals.astype(bool)
    compact = raw | np.concatenate([raw[1:], [True]])
    terminal_locs = np.nonzero(compact)[0]
    return terminal_locs[np.searchsorted(terminal_locs, np.arange(len(raw)), side="left")].astype(np.int32)


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate one dataset file; any defect is a one-line error naming the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as file:
            missing = [k for k in REQUIRED_KEYS if k not in file.files]
            if missing:
                fail(f"{path}: missing key(s) {missing}; a dataset file needs {list(REQUIRED_KEYS)}")
            arrays = {k: file[k] for k in REQUIRED_KEYS}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        fail(f"{path}: not a readable .npz dataset file ({type(err).__name__}: {err})")
    obs, actions, terminals = arrays["observations"], arrays["actions"], arrays["terminals"]
    n = len(obs)
    if n == 0:
        fail(f"{path}: the dataset is empty (0 rows)")
    if obs.ndim != 2 or actions.ndim != 2 or terminals.ndim != 1:
        fail(
            f"{path}: expected observations [N, obs_dim], actions [N, action_dim], terminals [N]; "
            f"got {obs.shape}, {actions.shape}, {terminals.shape}"
        )
    if len(actions) != n or len(terminals) != n:
        fail(
            f"{path}: observations, actions and terminals must have the same number of rows; "
            f"got {n}, {len(actions)}, {len(terminals)}"
        )
    if not terminals[-1]:
        fail(f"{path}: the last row must be a terminal (end of the last episode)")
    starts = np.concatenate([[0], np.nonzero(terminals)[0][:-1] + 1])
    lengths = np.diff(np.concatenate([starts, [n]]))
    if lengths.min() < 2:
        fail(f"{path}: every episode needs at least 2 rows; the shortest has {lengths.min()}")
    if not (np.isfinite(obs).all() and np.isfinite(actions).all()):
        fail(f"{path}: observations and actions must be finite (found NaN or inf)")
    return {
        "observations": obs.astype(np.float32, copy=False),
        "actions": actions.astype(np.float32, copy=False),
        "terminals": terminals.astype(bool),
    }


def shortest_episode_rows(arrays: dict[str, np.ndarray]) -> int:
    """Rows in the shortest episode of a file read by :func:`read_npz`."""
    terminal_locs = np.nonzero(arrays["terminals"])[0]
    return int(np.diff(np.concatenate([[-1], terminal_locs])).min())


def to_device(arrays: dict[str, np.ndarray], start_horizon: int = 0, narrow_goals: bool = False) -> Dataset:
    """Build the device dataset.

    start_horizon K: start rows satisfy i + K <= e(i), so a chunk a_i..a_{i+K-1} and its K-step next state
    s_{i+K} lie inside the trajectory (decisions: chunk starts inside the trajectory; K = 0 keeps every
    valid row). narrow_goals: random goals are drawn from the same narrowed rows (DQC's rule) instead of
    from all valid rows.
    """
    if start_horizon < 0:
        fail(f"start_horizon must be >= 0, got {start_horizon}")
    terminals = arrays["terminals"]
    traj_end = trajectory_ends(terminals)
    rows = np.arange(len(terminals))
    valid_rows = rows[~terminals]
    start_rows = valid_rows[valid_rows + start_horizon <= traj_end[valid_rows]]
    # Row 0 of an episode of R rows reaches e(0) = R - 2, so a K-action chunk needs R >= K + 2.
    shortest = shortest_episode_rows(arrays)
    if start_horizon + 2 > shortest:
        fail(
            f"a chunk of {start_horizon} actions does not fit in the dataset's shortest trajectory "
            f"({shortest} rows allow at most {shortest - 2}); use a smaller chunk size"
        )
    goal_rows = start_rows if narrow_goals else valid_rows
    return Dataset(
        observations=jnp.asarray(arrays["observations"]),
        actions=jnp.asarray(arrays["actions"]),
        traj_end=jnp.asarray(traj_end),
        start_rows=jnp.asarray(start_rows.astype(np.int32)),
        goal_rows=jnp.asarray(goal_rows.astype(np.int32)),
    )
