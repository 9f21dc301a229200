# Metrics as CSV: each stage's metrics.csv and PNG curves, and TorchRL's CSVLogger in logs/ under the run.
kind: csv
