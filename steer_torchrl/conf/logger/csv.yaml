# Metrics as CSV (and PNG curves) in each stage's directory.
kind: csv
