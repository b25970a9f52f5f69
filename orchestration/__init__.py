"""The sweep layer: YAML specs expanded into trials, run with Ray Tune (locally or on a cluster) and
tracked in MLflow, one run per trial. See `orchestration.cli` for the `hiqc sweep` commands."""
