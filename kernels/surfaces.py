"""TPMS implicit functions as Warp functions, and the registry ``SURFACES``.

Every surface function has the signature ``phi(q: wp.vec3, terms: wp.array2d(float)) -> float``
where ``q = 2*pi*r/a`` are the cell-normalised coordinates in radians (``r`` in mm, ``a`` the cell
size per axis, in mm). ``terms`` is only read by the general periodic surface (Shi et al. eq. 10);
each row is ``[A, hx, hy, hz, lambda, p]`` and the function is
``sum_k A_k cos((h_k . q) / lambda_k + p_k)``, i.e. ``A cos(2 pi (h . r/a) / lambda + p)``.
"""

import warp as wp

# ----------------------------------------------------------- separable surfaces
# Each surface but the general periodic one is a sum of products of sines and cosines of one
# coordinate each: ``phi(q) = combine(A(X), A(Y), A(Z))`` where ``A(x)`` holds
# ``(sin x, cos x, sin 2x, cos 2x)``. A surface's own function computes only the slots it uses;
# a CPU kernel sweeping an x row takes ``A(X)`` from a table made once per grid column
# (:func:`axis_terms`), bitwise the same values, so each node costs a few products instead of
# two or more sines.


@wp.func
def axis_terms(x: float) -> wp.vec4:
    """``(sin x, cos x, sin 2x, cos 2x)``: every slot a separable surface reads."""
    return wp.vec4(wp.sin(x), wp.cos(x), wp.sin(2.0 * x), wp.cos(2.0 * x))


@wp.func
def _sin_cos(x: float) -> wp.vec4:
    return wp.vec4(wp.sin(x), wp.cos(x), 0.0, 0.0)


@wp.func
def _cos(x: float) -> wp.vec4:
    return wp.vec4(0.0, wp.cos(x), 0.0, 0.0)


@wp.func
def _cos_cos2(x: float) -> wp.vec4:
    return wp.vec4(0.0, wp.cos(x), 0.0, wp.cos(2.0 * x))


@wp.func
def _cos2(x: float) -> wp.vec4:
    return wp.vec4(0.0, 0.0, 0.0, wp.cos(2.0 * x))


@wp.func
def _sin_cos_cos2(x: float) -> wp.vec4:
    return wp.vec4(wp.sin(x), wp.cos(x), 0.0, wp.cos(2.0 * x))


@wp.func
def gyroid_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Schoen G: sin X cos Y + sin Y cos Z + sin Z cos X."""
    return x[0] * y[1] + y[0] * z[1] + z[0] * x[1]


@wp.func
def gyroid(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Schoen G (:func:`gyroid_axes`)."""
    return gyroid_axes(_sin_cos(q[0]), _sin_cos(q[1]), _sin_cos(q[2]))


@wp.func
def schwarz_p_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Schwarz P (primitive): cos X + cos Y + cos Z."""
    return x[1] + y[1] + z[1]


@wp.func
def schwarz_p(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Schwarz P (:func:`schwarz_p_axes`)."""
    return schwarz_p_axes(_cos(q[0]), _cos(q[1]), _cos(q[2]))


@wp.func
def schwarz_d_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Schwarz D (diamond), Shi et al. Table 3: cos X cos Y cos Z - sin X sin Y sin Z."""
    return x[1] * y[1] * z[1] - x[0] * y[0] * z[0]


@wp.func
def schwarz_d(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Schwarz D (:func:`schwarz_d_axes`)."""
    return schwarz_d_axes(_sin_cos(q[0]), _sin_cos(q[1]), _sin_cos(q[2]))


@wp.func
def iwp_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Schoen I-WP: 2(cX cY + cY cZ + cZ cX) - (c2X + c2Y + c2Z)."""
    return 2.0 * (x[1] * y[1] + y[1] * z[1] + z[1] * x[1]) - (x[3] + y[3] + z[3])


@wp.func
def iwp(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Schoen I-WP (:func:`iwp_axes`)."""
    return iwp_axes(_cos_cos2(q[0]), _cos_cos2(q[1]), _cos_cos2(q[2]))


@wp.func
def neovius_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Neovius: 3(cX + cY + cZ) + 4 cX cY cZ."""
    return 3.0 * (x[1] + y[1] + z[1]) + 4.0 * x[1] * y[1] * z[1]


@wp.func
def neovius(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Neovius (:func:`neovius_axes`)."""
    return neovius_axes(_cos(q[0]), _cos(q[1]), _cos(q[2]))


@wp.func
def lidinoid_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Lidinoid: 0.5(s2X cY sZ + s2Y cZ sX + s2Z cX sY) - 0.5(c2X c2Y + c2Y c2Z + c2Z c2X) + .15"""
    a = x[2] * y[1] * z[0] + y[2] * z[1] * x[0] + z[2] * x[1] * y[0]
    b = x[3] * y[3] + y[3] * z[3] + z[3] * x[3]
    return 0.5 * a - 0.5 * b + 0.15


@wp.func
def lidinoid(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Lidinoid (:func:`lidinoid_axes`)."""
    return lidinoid_axes(axis_terms(q[0]), axis_terms(q[1]), axis_terms(q[2]))


@wp.func
def fischer_koch_s_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Fischer-Koch S: c2X sY cZ + c2Y sZ cX + c2Z sX cY."""
    return x[3] * y[0] * z[1] + y[3] * z[0] * x[1] + z[3] * x[0] * y[1]


@wp.func
def fischer_koch_s(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Fischer-Koch S (:func:`fischer_koch_s_axes`)."""
    return fischer_koch_s_axes(_sin_cos_cos2(q[0]), _sin_cos_cos2(q[1]), _sin_cos_cos2(q[2]))


@wp.func
def frd_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Schoen F-RD: 4 cX cY cZ - (c2X c2Y + c2Y c2Z + c2Z c2X)."""
    return 4.0 * x[1] * y[1] * z[1] - (x[3] * y[3] + y[3] * z[3] + z[3] * x[3])


@wp.func
def frd(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Schoen F-RD (:func:`frd_axes`)."""
    return frd_axes(_cos_cos2(q[0]), _cos_cos2(q[1]), _cos_cos2(q[2]))


@wp.func
def rod_axes(x: wp.vec4, y: wp.vec4, z: wp.vec4) -> float:
    """Rod surface of Shi et al. Table 3: 4 cos 2X + 4 cos 2Y + 3 (rods along z)."""
    return 4.0 * x[3] + 4.0 * y[3] + 3.0


@wp.func
def rod(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """Rod surface (:func:`rod_axes`)."""
    return rod_axes(_cos2(q[0]), _cos2(q[1]), _cos2(q[2]))


@wp.func
def periodic(q: wp.vec3, terms: wp.array2d(dtype=float)) -> float:
    """General periodic surface, Shi et al. eq. (10): sum_k A_k cos((h_k . q)/lambda_k + p_k)."""
    s = float(0.0)  # noqa: UP018 -- Warp needs float() to make a mutable loop variable
    for k in range(terms.shape[0]):
        h = wp.vec3(terms[k, 1], terms[k, 2], terms[k, 3])
        s += terms[k, 0] * wp.cos(wp.dot(h, q) / terms[k, 4] + terms[k, 5])
    return s


SURFACES = {
    "gyroid": gyroid,
    "schwarz-p": schwarz_p,
    "schwarz-d": schwarz_d,
    "iwp": iwp,
    "neovius": neovius,
    "lidinoid": lidinoid,
    "fischer-koch-s": fischer_koch_s,
    "frd": frd,
    "rod": rod,
    "periodic": periodic,
}
"""Surface name (as on the command line) -> Warp function."""

SEPARABLE = {
    "gyroid": gyroid_axes,
    "schwarz-p": schwarz_p_axes,
    "schwarz-d": schwarz_d_axes,
    "iwp": iwp_axes,
    "neovius": neovius_axes,
    "lidinoid": lidinoid_axes,
    "fischer-koch-s": fischer_koch_s_axes,
    "frd": frd_axes,
    "rod": rod_axes,
}
"""Surface name -> ``combine(A(X), A(Y), A(Z))`` of :func:`axis_terms` (bitwise the surface's
own function), for every surface but the general periodic one."""


@wp.func
def network(phi: float, level: float) -> float:
    """Solid function of a network solid: solid where ``phi <= level``."""
    return phi - level


@wp.func
def sheet(phi: float, level: float) -> float:
    """Solid function of a sheet solid: solid where ``|phi| <= level`` (level = half-thickness)."""
    return wp.abs(phi) - level


KINDS = {"network": network, "sheet": sheet}
"""Solid kind -> Warp function turning (phi, level) into a solid function (<= 0 is solid)."""
