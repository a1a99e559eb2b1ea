"""The scan-to-print run: a CT volume to a graded scaffold in one call
(:mod:`~scaffold.pipeline.run`), and the TOML recipes that write a command's options
down once (:mod:`~scaffold.pipeline.recipes`).

Follows imaging and generation.
"""
