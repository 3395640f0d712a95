"""Shipped study descriptions (TOML), loaded by name with :func:`deep.study.load_study`."""
