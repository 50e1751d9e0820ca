"""Simulated tasks: each a system, a ground-truth demonstrator and the paper's metrics."""
