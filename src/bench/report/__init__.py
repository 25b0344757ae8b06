"""A sweep's report, written from what MLflow holds: its tables, contrasts and verdicts, statistics,
plots and the Markdown and HTML it renders (`python -m bench.report`, build.py)."""
