"""hiqc: HiQC and its eight baselines for offline goal-conditioned RL on OGBench (JAX, Flax, Optax).

This package is the algorithm library. It knows nothing of Ray or MLflow: the sweep layer
(`orchestration/`) and the dashboards (`dashboards/`) build on it, never the other way round. The
names a run is recorded under (MLflow tags, metrics, run names) are defined once in `hiqc.schema`.
"""

__version__ = "0.1.0"
