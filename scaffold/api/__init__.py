"""The front door: the functions ``import scaffold`` exposes
(:mod:`~scaffold.api.functions`), their result objects (:mod:`~scaffold.api.results`)
and their progress bars (:mod:`~scaffold.api.progress`).

Above every stage; the command line (:mod:`scaffold.cli`) is a thin layer over it.
"""
