# Log nothing (the progress bar and the final test table are still written).
backend: none
