# TorchRL's CSVLogger: one `step,value` file per metric under <run dir>/logs/scalars/. Needs nothing.
backend: csv
