"""Evaluation: how a chunk of trials is simulated (``trials``), the one evaluation loop with the
paper's metrics (``evaluate``, on this process or on Ray: ``ray_backend``), the paper's findings
and how each is measured, plot helpers shared with the figure scripts, and the benchmark that
scores policies against each other (``benchmark_config``, ``headroom``, ``benchmark``,
``benchmark_report``)."""
