"""The names a run is recorded under, defined once: its MLflow tags, metrics, dataset input, artifacts
and run name (docs/tracking.md describes each).

`hiqc train` writes the same metric names to its local `metrics.jsonl`, the sweep layer
(`orchestration/tracking.py`) writes all of them to MLflow, and the dashboards (`dashboards/fetch.py`)
read them back, so they live here, in the lowest layer: pure constants and small pure functions, with
no MLflow import. The strings are persisted: changing one makes earlier stores unreadable.

Vocabulary: a *trial* is one Ray Tune trial (one process training a group of seeds); a *run* is one
seed of a trial, which is one MLflow run.
"""

from __future__ import annotations

import json
from typing import Any

# --- Tags of a run ---
SWEEP_TAG = "hiqc.sweep"
METHOD_TAG = "hiqc.method"
ENV_TAG = "hiqc.env"
SEED_TAG = "hiqc.seed"
# The key of one run; runs written before it had this name carry it as OLD_RUN_KEY_TAG, and still read
# (`run_key_of`).
RUN_KEY_TAG = "hiqc.run_key"
OLD_RUN_KEY_TAG = "hiqc.trial_key"
VARIANT_TAG = "hiqc.variant"
OVERRIDES_TAG = "hiqc.overrides"
AXIS_TAG_PREFIX = "hiqc.axis."
GIT_COMMIT_TAG = "hiqc.git_commit"
VERSIONS_TAG = "hiqc.versions"
FAILURE_TAG = "hiqc.failure"
ATTEMPTS_TAG = "hiqc.attempts"
# What a run computes (orchestration/identity.py): a hash of its method, dataset and its content, resolved
# config, seed and the `hiqc/` source; and the same without the source, for `reuse: any-code`.
RUN_IDENTITY_TAG = "hiqc.identity"
ANY_CODE_IDENTITY_TAG = "hiqc.identity_any_code"
# On a run copied from a FINISHED run of the same identity instead of trained: JSON naming the source.
REUSED_FROM_TAG = "hiqc.reused_from"
# In place of SWEEP_TAG on a run that an extended sweep's spec no longer asks for: the sweep's name. The
# run stays in MLflow, out of the sweep's status and report, and goes back when the spec asks for it again.
LEFT_SWEEP_TAG = "hiqc.left_sweep"
# How many times the run's trial was preempted (SIGTERMed, checkpointed and retried); absent: never.
PREEMPTIONS_TAG = "hiqc.preemptions"
# The accelerator (or `cpu`) a run trained on, as JAX names it: `hiqc sweep plan` reads its speed by it.
DEVICE_TAG = "hiqc.device"
# What makes an MLflow run an hiqc run: a run without all of them is counted, not used.
IDENTITY_TAGS = (METHOD_TAG, ENV_TAG, SEED_TAG)
# The variant of a run without grid values.
DEFAULT_VARIANT = "default"
# Prefixes of the failure tag: a run whose loss went non-finite, and one whose trial errored.
DIVERGED_PREFIX = "diverged: "
ERRORED_PREFIX = "errored: "

# --- MLflow's own tags ---
# The experiment's kind: the UI opens a "Model training" experiment on its runs, not on its GenAI page.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING_KIND = "custom_model_development"
# The standard source tags of a run.
SOURCE_TYPE_TAG = "mlflow.source.type"
SOURCE_NAME_TAG = "mlflow.source.name"
SOURCE_TAGS = {SOURCE_TYPE_TAG: "JOB", SOURCE_NAME_TAG: "orchestration/trainable.py"}
SOURCE_GIT_COMMIT_TAG = "mlflow.source.git.commit"  # the commit without GIT_COMMIT_TAG's "-dirty"

# --- The dataset input of a run ---
DATASET_CONTEXT_TAG = "mlflow.data.context"  # MLflow's input tag (mlflow.utils.mlflow_tags)
DATASET_CONTEXT = "train"
DATASET_SOURCE_TYPES = ("ogbench", "generated", "directory")
DATASET_DIGEST_LENGTH = 16

# --- Metrics (MLflow step = gradient step) ---
TRAIN_PREFIX = "train/"
VAL_PREFIX = "val/"
EVAL_PREFIX = "eval/"
EVAL_SUFFIX = "_success"
# Logged at every log interval (so also at every evaluation): its last step is where a run got to.
STEPS_PER_SECOND_METRIC = "perf/steps_per_second"
PROGRESS_METRIC = STEPS_PER_SECOND_METRIC
# The evaluation tasks of every OGBench env, and the keys of an evaluation's results: `task1` ..
# `task5` and `overall` (the mean of the task rates).
TASK_IDS = (1, 2, 3, 4, 5)
OVERALL_RESULT = "overall"


def run_key_of(tags: dict[str, str]) -> str | None:
    """A run's key, from its tags, under the tag's name now or before."""
    return tags.get(RUN_KEY_TAG, tags.get(OLD_RUN_KEY_TAG))


def train_metric(loss: str) -> str:
    """`train/<loss>`: a loss's mean over a log interval."""
    return TRAIN_PREFIX + loss


def val_metric(loss: str) -> str:
    """`val/<loss>`: a loss on one batch of the validation split."""
    return VAL_PREFIX + loss


def task_result(task: int) -> str:
    """The key of task `task`'s success rate in an evaluation's results: `task<N>`."""
    return f"task{task}"


def eval_metric(result: str) -> str:
    """`eval/<result>_success`: the metric of an evaluation result (`task1` .. `task5`, `overall`)."""
    return EVAL_PREFIX + result + EVAL_SUFFIX


def eval_task_metric(task: int) -> str:
    """`eval/task<N>_success`."""
    return eval_metric(task_result(task))


EVAL_TASK_METRICS: tuple[str, ...] = tuple(eval_task_metric(task) for task in TASK_IDS)
EVAL_OVERALL_METRIC = eval_metric(OVERALL_RESULT)

# --- Artifacts of a run ---
CONFIG_ARTIFACT = "config.json"
SPEC_ARTIFACT = "spec.yaml"
# A maze run's final evaluation: one picture per task of its first episodes' paths (`task<N>.png`) and
# their numbers (`paths.npz`), as `hiqc.episode_paths` writes them.
PATHS_ARTIFACT = "episode_paths"


# --- Tag values and run names ---
def axis_tag(key: str) -> str:
    """`hiqc.axis.<key>`: a grid axis's value."""
    return AXIS_TAG_PREFIX + key


def axes_of_tags(tags: dict[str, str]) -> dict[str, str]:
    """The grid values of a run's tags, by axis key, sorted."""
    return {
        key.removeprefix(AXIS_TAG_PREFIX): value
        for key, value in sorted(tags.items())
        if key.startswith(AXIS_TAG_PREFIX)
    }


def axis_value_label(value: Any) -> str:
    """How a grid value appears in a variant label and an `hiqc.axis.<key>` tag: strings as is."""
    return value if isinstance(value, str) else json.dumps(value)


def hiqc_tags(
    *,
    sweep: str,
    method: str,
    env: str,
    seed: int,
    key: str,
    variant: str,
    overrides: dict[str, Any],
    axes: dict[str, str],
    git_commit: str,
    versions: dict[str, str],
) -> dict[str, str]:
    """The `hiqc.*` tags a run starts with (docs/tracking.md): its identity, its overrides, its grid
    values (`axes`: axis_value_label by key) and its provenance."""
    return {
        SWEEP_TAG: sweep,
        METHOD_TAG: method,
        ENV_TAG: env,
        SEED_TAG: str(seed),
        RUN_KEY_TAG: key,
        VARIANT_TAG: variant,
        OVERRIDES_TAG: json.dumps(overrides, sort_keys=True),
        GIT_COMMIT_TAG: git_commit,
        VERSIONS_TAG: json.dumps(versions, sort_keys=True),
        **{axis_tag(axis): label for axis, label in axes.items()},
    }


def variant_label(labels: dict[str, str]) -> str:
    """What distinguishes a run from its sweep's other runs of the same method, env and seed: its grid
    values (`labels`: axis_value_label by key) as `key=value,...`, DEFAULT_VARIANT without any."""
    return ",".join(f"{key}={label}" for key, label in sorted(labels.items())) or DEFAULT_VARIANT


def run_name(method: str, env: str, seeds: list[int], variant: str = DEFAULT_VARIANT) -> str:
    """`<method>/<env>/s<seeds>[/<variant>]`: the name of a run (one seed), or of a trial (its seeds,
    comma-separated); the default variant is left out."""
    name = f"{method}/{env}/s{','.join(str(seed) for seed in seeds)}"
    return name if variant == DEFAULT_VARIANT else f"{name}/{variant}"
