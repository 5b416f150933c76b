"""Where a run's messages go: the run log (``run.mcap``: its channels, the recorder, the writer process's
feed over a pipe, the reader), the run folder, the operator's events and the service's own log."""
