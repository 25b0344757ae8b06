# A shared MLflow server (e.g. `mlflow server --backend-store-uri postgresql://... ` on a lab
# machine). The URI comes from the environment, never from a committed file; credentials too:
# MLflow reads MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD itself. The URI is logged
# without any user:password part.
uri: ${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}
experiment: bench
