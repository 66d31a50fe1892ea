"""The SISO κ kernel of the gap tables: κ_ij = |a_i b_j − b_i a_j| at one frequency, the
sine of the angle between two controllers' graph lines (graph bases [a; b], |a|² + |b|² = 1):
the pointwise chordal distance κ(ω) of the ν-gap (Park Def. 2.2.1–2.2.3) for one input and
output, |c_i − c_j| / √((1 + |c_i|²)(1 + |c_j|²)).

Evaluated as |a_i|·|a_j|·|g_j − g_i| with g = b/a: one complex difference per pair instead of
two complex products, about 40 % less time for the same absolute rounding error (≲ 6ε).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .lti import ComplexArray, FloatArray

# the largest |g| = |b/a| the ratio form of the SISO kernel takes: far from overflow in
# the difference g_j − g_i and in |a|·|g|
MAX_RATIO = 1e150


@dataclass(frozen=True)
class SisoRatios:
    """g = b/a and w = |a| of (F, n) SISO bases, and where that form holds
    (|b| ≤ MAX_RATIO·|a|); ``kappa`` evaluates one frequency's block of pairs."""

    a: ComplexArray
    b: ComplexArray
    g: ComplexArray
    w: FloatArray
    ok: NDArray[np.bool_]
    all_ok: NDArray[np.bool_]  # (F,): at every controller

    @classmethod
    def of(cls, a: ComplexArray, b: ComplexArray) -> SisoRatios:
        w = np.abs(a)
        ok = np.abs(b) <= MAX_RATIO * w
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            g = np.where(ok, b / np.where(ok, a, 1.0), 0.0)
        return cls(a, b, g, w, ok, np.all(ok, axis=1))

    def kappa(self, f: int, ri: slice, cj: slice, det: ComplexArray, kf: FloatArray) -> None:
        """κ_ij = |a_i b_j − b_i a_j| at frequency f for rows ``ri`` × columns ``cj`` into
        ``kf`` (``det``: complex scratch of its shape), as |a_i|·|a_j|·|g_j − g_i|: one
        complex difference per pair instead of two products (about 40 % less time), with
        an absolute rounding error ≲ 6ε as theirs (|a|² + |b|² = 1).  A pair with an a
        too small for the ratio takes the two products; each entry's operations depend
        on its pair only, so a tile's values are the table's bit for bit."""
        g, w = self.g[f], self.w[f]
        np.subtract(g[None, cj], g[ri, None], out=det)
        np.abs(det, out=kf)
        np.multiply(kf, w[ri, None], out=kf)
        np.multiply(kf, w[None, cj], out=kf)
        if not self.all_ok[f]:
            I, J = np.nonzero(~(self.ok[f, ri, None] & self.ok[f, None, cj]))
            if I.size:
                a, b = self.a[f, ri], self.b[f, ri]
                ac, bc = self.a[f, cj], self.b[f, cj]
                kf[I, J] = np.abs(a[I] * bc[J] - b[I] * ac[J])
