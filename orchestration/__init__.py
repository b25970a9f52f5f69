"""The sweep layer: YAML specs expanded into trials (Ray Tune trials, each training a group of seeds)
and runs (one seed each, one MLflow run), run with Ray Tune (locally or on a cluster) and tracked in
MLflow. See `orchestration.cli` for the `hiqc sweep` commands."""
