"""The processes a run starts beside its own, each a ``python -m`` entry point: the run log's writer
(``log_process``) and the live view's server (``live_server``)."""
