"""dashboards: the paper's tables and figures, and an HTML report, from a sweep's MLflow runs.

Reads exactly what docs/tracking.md says the sweep layer writes. The layers point one way: this
package may use `hiqc` and `orchestration`, neither of them uses it.

- `fetch`, `history_cache`: paged reading of a sweep's runs and metric histories from MLflow, and
  the histories kept on disk between reports
- `aggregate`: per-run scores, the method x task table with bootstrap CIs, curves
- `bootstrap`, `suite_metrics`: percentile-bootstrap CIs, IQM and probability of improvement
- `tables`, `plots`, `report`, `report_html`: Markdown/CSV/LaTeX/HTML tables, matplotlib figures, the
  report's files and its report.html
- `goals`: per-goal tables (success on each evaluation task of each environment)
- `export`: the raw data out (scores.csv, scores.npz as rliable takes it) and the table rebuilt from it
- `compare`: per-task differences between two methods
- `sweep_compare`: two sweeps side by side, their runs paired, with `--fail-on-drop`
- `paper`: the seed paper's main table and a measured table set beside it
- `cli`: the `report` and `compare` subcommands of `hiqc`
- `browser`: headless-Chromium screenshots and console checks of a report
- `demo`: a realistic synthetic sweep in an MLflow store, for trying the pipeline out
"""
