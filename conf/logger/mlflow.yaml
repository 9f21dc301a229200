# Metrics to an MLflow file store in logs/ under the run: pip install 'steer-torchrl[mlflow]'.
kind: mlflow
