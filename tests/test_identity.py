"""A run's identity (orchestration/identity.py): what it computes, whatever sweep asks for it. Nothing
here starts Ray or MLflow."""

from __future__ import annotations

import shutil
from pathlib import Path

import yaml

from orchestration.identity import LIBRARY_DIRECTORY, library_source_hash, sweep_identities
from orchestration.sweep import load_spec

REPO = Path(__file__).resolve().parent.parent
POINTMAZE = "pointmaze-medium-navigate-v0"
GENERATED = {"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}


def sweep_of(tmp_path: Path, name: str, **fields):
    spec = {"name": name, "methods": ["hiqc"], "environments": [GENERATED], "seeds": [0, 1], **fields}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"storage": str(tmp_path / "sweeps"), **spec}))
    return load_spec(path)


def by_name(sweep, identities) -> dict[str, str]:
    return {run.name: identities[run.key].library for run in sweep.runs}


def test_identity_is_what_a_run_computes_not_the_sweep_that_asks(tmp_path):
    plain = sweep_of(tmp_path, "plain")
    # Another name, the registry's default written out as an override, the seeds in another order.
    spelled_out = sweep_of(tmp_path, "other", overrides={"policy": "flow"}, seeds=[1, 0])
    assert {run.key for run in plain.runs}.isdisjoint(run.key for run in spelled_out.runs)
    assert by_name(plain, sweep_identities(plain)) == by_name(spelled_out, sweep_identities(spelled_out))
    identities = {identity.library for identity in sweep_identities(plain).values()}
    assert len(identities) == len(plain.runs)  # the seed counts
    for changed in (
        {"overrides": {"policy": "gaussian"}},
        {"training": {"steps": 2000}},
        {"training": {"eval_episodes": 3}},
        {"overrides": {"batch_size": 512}},
        {"environments": [{**GENERATED, "data_seed": 1}]},
        {"environments": [{**GENERATED, "episodes": 11}]},
    ):
        other = sweep_of(tmp_path, "changed", **changed)
        assert set(by_name(other, sweep_identities(other)).values()).isdisjoint(identities)


def test_a_directory_dataset_is_identified_by_its_files(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for name in ("pointmaze-medium-navigate-v0.npz", "pointmaze-medium-navigate-v0-val.npz"):
        (data / name).write_bytes(b"episodes")
    source = {"id": POINTMAZE, "source": "directory", "directory": str(data)}
    first = sweep_of(tmp_path, "dir", environments=[source])
    moved = tmp_path / "moved"
    shutil.copytree(data, moved)
    elsewhere = sweep_of(tmp_path, "dir2", environments=[{**source, "directory": str(moved)}])
    assert by_name(first, sweep_identities(first)) == by_name(elsewhere, sweep_identities(elsewhere))
    (moved / "pointmaze-medium-navigate-v0.npz").write_bytes(b"other episodes")
    changed = by_name(elsewhere, sweep_identities(elsewhere))
    assert set(changed.values()).isdisjoint(by_name(first, sweep_identities(first)).values())


def test_a_library_change_gives_new_identities_and_a_docs_or_orchestration_change_does_not(tmp_path):
    """On copies of the repository: an edit of `hiqc/` changes every identity (not the one without the
    source), an edit of the docs or of orchestration changes none."""
    sweep = sweep_of(tmp_path, "code")
    before = sweep_identities(sweep)
    copies = {}
    for name in ("docs", "library"):
        copies[name] = tmp_path / name
        for part in ("hiqc", "orchestration", "docs"):
            shutil.copytree(REPO / part, copies[name] / part, ignore=shutil.ignore_patterns("__pycache__"))
    assert library_source_hash(copies["docs"] / "hiqc") == library_source_hash(LIBRARY_DIRECTORY)
    with (copies["docs"] / "docs" / "tracking.md").open("a") as docs:
        docs.write("\nA sentence more.\n")
    with (copies["docs"] / "orchestration" / "driver.py").open("a") as orchestration:
        orchestration.write("\n# A comment more.\n")
    assert sweep_identities(sweep, copies["docs"] / "hiqc") == before
    with (copies["library"] / "hiqc" / "train.py").open("a") as library:
        library.write("\n# A comment more.\n")
    after = sweep_identities(sweep, copies["library"] / "hiqc")
    for key, identity in before.items():
        assert after[key].library != identity.library and after[key].any_code == identity.any_code


def test_the_paper_sweeps_share_44_of_their_436_runs():
    """ablation_flow's flow cells are paper_main's HiQC cells, and each sensitivity grid holds scene-play's
    default value: counted from the expanded runs' resolved configs, without identities."""
    import json

    names = ("paper_main", "ablation_flow", "sensitivity_chunk", "sensitivity_subgoal")
    sweeps = [load_spec(REPO / "sweeps" / f"{name}.yaml") for name in names]
    runs = [run for sweep in sweeps for run in sweep.runs]
    distinct = {json.dumps(run.config, sort_keys=True) for run in runs}
    assert (len(runs), len(distinct)) == (436, 392)
    identities = {identity.library for sweep in sweeps for identity in sweep_identities(sweep).values()}
    assert len(identities) == 392
