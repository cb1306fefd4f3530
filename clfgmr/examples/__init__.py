"""Runnable examples (``python -m clfgmr.examples.quickstart``)."""
