"""Runnable examples (``python -m sb3_mistransfer.examples.<name>``)."""
