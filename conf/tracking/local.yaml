# MLflow in a SQLite file in the working directory (never the retired ./mlruns file store).
uri: sqlite:///mlflow.db
experiment: bench
