"""Tools run from the checkout: ``python -m tools.<name>``."""
