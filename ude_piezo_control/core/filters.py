"""The UDE filter G_f(s): internal-model filter of eq. (10)/(33) and the first-order low-pass.

Eq. (10) writes the filter through its complement,

    1 - G_f(s) = N(s) / D(s),
    N(s) = s prod_n (s^2 + (n w)^2),                 (the internal model: integrator, resonators)
    D(s) = (s + alpha) prod_n (s^2 + alpha_n s + beta_n),

with N and D monic of the same degree, so G_f = (D - N) / D is strictly proper, stable when D is
Hurwitz (alpha, alpha_n, beta_n > 0), and exactly 1 (unity gain, zero phase) at s = j n w
because N vanishes there. With no harmonics, N = s and D = s + alpha: G_f = alpha / (s + alpha),
the first-order low-pass 1 / (T_f s + 1) of Remark 1 with T_f = 1 / alpha.

Polynomials are never expanded into coefficients (they span 1e5 .. 1e20 and more): everything is
evaluated from the factors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ParameterError


@dataclass(frozen=True)
class Harmonic:
    """One resonator of the internal model: the factor s^2 + (n w)^2 over s^2 + alpha_n s + beta_n.

    Parameters
    ----------
    multiple
        The frequency multiplier n (>= 1).
    alpha_rad_s
        alpha_n in rad/s (> 0).
    beta_rad2_s2
        beta_n in rad^2/s^2 (> 0).
    """

    multiple: int
    alpha_rad_s: float
    beta_rad2_s2: float


@dataclass(frozen=True)
class UDEFilter:
    """G_f(s) of eq. (10), continuous time.

    Parameters
    ----------
    alpha_rad_s
        alpha, the real pole of D, rad/s (> 0).
    frequency_hz
        Base frequency f of the internal model (w = 2 pi f); unused without harmonics.
    harmonics
        The resonators; empty for the first-order low-pass filter.
    """

    alpha_rad_s: float
    frequency_hz: float = 0.0
    harmonics: tuple[Harmonic, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, 'harmonics', tuple(self.harmonics))
        if not (math.isfinite(self.alpha_rad_s) and self.alpha_rad_s > 0.0):
            raise ParameterError(
                'filter_alpha_rad_s',
                self.alpha_rad_s,
                'must be > 0 (a Hurwitz filter denominator)',
            )
        if self.harmonics and not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0.0):
            raise ParameterError(
                'internal_model_frequency_hz',
                self.frequency_hz,
                'must be > 0 when harmonics are given',
            )
        seen: set[int] = set()
        for i, h in enumerate(self.harmonics):
            if int(h.multiple) != h.multiple or h.multiple < 1:
                raise ParameterError(
                    f'internal_model_harmonics[{i}]', h.multiple, 'must be an integer >= 1'
                )
            if h.multiple in seen:
                raise ParameterError(
                    f'internal_model_harmonics[{i}]', h.multiple, 'must not repeat a harmonic'
                )
            seen.add(h.multiple)
            if not (math.isfinite(h.alpha_rad_s) and h.alpha_rad_s > 0.0):
                raise ParameterError(
                    f'internal_model_alpha_rad_s[{i}]',
                    h.alpha_rad_s,
                    'must be > 0 (a Hurwitz filter denominator)',
                )
            if not (math.isfinite(h.beta_rad2_s2) and h.beta_rad2_s2 > 0.0):
                raise ParameterError(
                    f'internal_model_beta_rad2_s2[{i}]',
                    h.beta_rad2_s2,
                    'must be > 0 (a Hurwitz filter denominator)',
                )

    @staticmethod
    def low_pass(time_constant_s: float) -> 'UDEFilter':
        """The first-order filter G_f = 1 / (T_f s + 1) of Remark 1."""
        if not (math.isfinite(time_constant_s) and time_constant_s > 0.0):
            raise ParameterError('filter_time_constant_s', time_constant_s, 'must be > 0')
        return UDEFilter(1.0 / time_constant_s)

    @staticmethod
    def internal_model(
        frequency_hz: float, alpha_rad_s: float, harmonics: Sequence[tuple[int, float, float]]
    ) -> 'UDEFilter':
        """Eq. (10) with harmonics given as (n, alpha_n, beta_n) triples."""
        return UDEFilter(
            alpha_rad_s,
            frequency_hz,
            tuple(Harmonic(int(n), float(a), float(b)) for n, a, b in harmonics),
        )

    @staticmethod
    def paper(frequency_hz: float) -> 'UDEFilter':
        """Eq. (33) with the paper's parameters (Section IV.B)."""
        return UDEFilter.internal_model(
            frequency_hz, 1000.0, [(1, 1800.0 * math.pi, 810000.0 * math.pi**2)]
        )

    @property
    def omega_rad_s(self) -> float:
        """Base angular frequency w = 2 pi f."""
        return 2.0 * math.pi * self.frequency_hz

    @property
    def internal_model_frequencies_rad_s(self) -> tuple[float, ...]:
        """The frequencies n w at which G_f is exactly 1."""
        return tuple(h.multiple * self.omega_rad_s for h in self.harmonics)

    @property
    def order(self) -> int:
        """Degree of N and D."""
        return 1 + 2 * len(self.harmonics)

    def n_of(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Evaluate N(s) = s prod (s^2 + (n w)^2)."""
        s = np.asarray(s, dtype=complex)
        out = s.copy()
        for om in self.internal_model_frequencies_rad_s:
            out = out * (s * s + om * om)
        return out

    def d_of(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Evaluate D(s) = (s + alpha) prod (s^2 + alpha_n s + beta_n)."""
        s = np.asarray(s, dtype=np.complex128)
        out = np.asarray(s + self.alpha_rad_s, dtype=np.complex128)
        for h in self.harmonics:
            out = out * (s * s + h.alpha_rad_s * s + h.beta_rad2_s2)
        return out

    def one_minus_gf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Evaluate 1 - G_f(s) = N(s) / D(s)."""
        return self.n_of(s) / self.d_of(s)

    def gf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Evaluate G_f(s)."""
        return 1.0 - self.one_minus_gf(s)

    def d_leading_sum(self) -> float:
        """Coefficient of s^(deg - 1) in D minus that in N (the latter is zero)."""
        return self.alpha_rad_s + sum(h.alpha_rad_s for h in self.harmonics)

    def denominator_roots(self) -> NDArray[np.complex128]:
        """Roots of D (the filter poles), from the factors."""
        roots = [complex(-self.alpha_rad_s)]
        for h in self.harmonics:
            roots.extend(np.roots([1.0, h.alpha_rad_s, h.beta_rad2_s2]).astype(complex))
        return np.array(roots)
