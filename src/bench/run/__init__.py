"""One job of `python -m bench`: compose and check it (bench.config), train it through Lightning,
score it, and log it to MLflow (bench.tracking); in a multirun, join its sweep (bench.sweep)."""
