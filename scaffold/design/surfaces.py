"""The closed sets of names a lattice design chooses from: surfaces and solid kinds.

Kept apart from the specs so that grading (which validates a blend's surface) and
the specs (which parse gradings) both import them downward.
"""

from __future__ import annotations

SURFACE_NAMES = (
    "gyroid",
    "schwarz-p",
    "schwarz-d",
    "iwp",
    "neovius",
    "lidinoid",
    "fischer-koch-s",
    "frd",
    "rod",
    "periodic",
)
"""Surfaces available (``periodic`` is Shi et al. eq. 10 with user-given terms)."""

KIND_NAMES = ("network", "sheet")
"""Solid kinds: ``network`` is solid where ``phi <= c``; ``sheet`` where ``|phi| <= t``."""
