"""Evaluation: the one evaluation loop with the paper's metrics, the paper's findings and how
each is measured, plot helpers shared with the figure scripts, and the benchmark that scores
policies against each other."""
