"""Sweeps submitted to a Ray cluster as Ray Jobs.

`submit_sweep` (on the submitting machine) validates the spec, then submits a job whose working directory is
this project (uploaded by Ray, which leaves out .git, .venv and what .gitignore lists) and whose environment
carries the spec's text and the submitting checkout's git commit (the upload has no .git). `main` is that
job's entrypoint: the sweep driver, run on the cluster, connecting to it through the $RAY_ADDRESS that Ray
Jobs sets.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from hiqc.errors import HiqcError, fail
from orchestration import cluster
from orchestration.driver import check_storage, run_sweep
from orchestration.spec import has_credentials
from orchestration.status import counted
from orchestration.storage import depends_on_working_directory
from orchestration.sweep import Sweep, parse_spec
from orchestration.sweep_files import JOB_FILE, SPEC_FILE, write_json
from orchestration.tracking import git_commit

SPEC_ENV = "HIQC_SWEEP_SPEC"
COMMIT_ENV = "HIQC_GIT_COMMIT"


def submit_sweep(sweep: Sweep, address: str, tracking_uri: str | None) -> int:
    if tracking_uri and has_credentials(tracking_uri):
        fail(
            "--tracking-uri: credentials in the URI would be visible in the job's entrypoint on the cluster; "
            "set MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD in the cluster's environment instead"
        )
    storage = sweep.spec.storage
    if depends_on_working_directory(storage):
        fail(
            f"storage: {storage!r} is relative, and a job's working directory is a temporary copy of the project; "
            f"use an absolute path or one under ~ (the head node's home)"
        )
    check_storage(sweep, tracking_uri)
    client = cluster.job_client(address)
    entrypoint = "python -m orchestration.job" + (
        f" --tracking-uri {shlex.quote(tracking_uri)}" if tracking_uri else ""
    )
    job_id = client.submit_job(
        entrypoint=entrypoint,
        runtime_env={
            "working_dir": str(cluster.PROJECT_ROOT),
            "env_vars": {SPEC_ENV: sweep.text, COMMIT_ENV: git_commit(cluster.PROJECT_ROOT)},
        },
        metadata={"hiqc_sweep": sweep.name},
    )
    sweep.directory.mkdir(parents=True, exist_ok=True)
    (sweep.directory / SPEC_FILE).write_text(sweep.text)
    write_json(sweep, JOB_FILE, {"job_id": job_id, "address": address})
    print(job_id)
    print(
        f"submitted sweep {sweep.name} ({counted(len(sweep.trials), 'trial')}, {counted(len(sweep.runs), 'run')}) "
        f"to {address} as job {job_id}"
    )
    print(f"follow it: ray job logs --follow {job_id} --address {address}")
    print(f"its runs: hiqc sweep status {sweep.name} --storage {sweep.directory.parent}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m orchestration.job", description="the driver of a submitted sweep")
    parser.add_argument("--tracking-uri", dest="tracking_uri", default=None)
    args = parser.parse_args(argv)
    try:
        if SPEC_ENV not in os.environ:
            fail(f"${SPEC_ENV} is not set: this is the entrypoint of a job that `hiqc sweep submit` starts")
        sweep = parse_spec(os.environ[SPEC_ENV], "submitted spec")
        return run_sweep(sweep, "run", None, args.tracking_uri, commit=os.environ.get(COMMIT_ENV))
    except HiqcError as err:
        print(f"hiqc: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
