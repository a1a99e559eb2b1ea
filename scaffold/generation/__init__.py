"""Generation: one TPMS scaffold from its specs to a closed mesh and a report, whole
(:mod:`~scaffold.generation.generate`) or brick by brick out of core
(:mod:`~scaffold.generation.tiled`). Pure: no files are written here.

Follows design, fields and meshing.
"""
