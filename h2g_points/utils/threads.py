"""Thread count of torch and of the C++/OpenMP cores (config key ``num_threads``)."""

from __future__ import annotations


def apply_num_threads(cfg) -> None:
    """Set torch's (and so the C++ cores') thread count from ``cfg.num_threads`` when it is > 0.

    Every pipeline entry point calls this (the CLI verbs and the library functions they run), so that
    ``num_threads`` holds whether the pipeline is driven from the command line or from Python.
    """
    n = int(getattr(cfg, "num_threads", 0) or 0)
    if n > 0:
        import torch

        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
