"""What the sky and telescope do: AO residuals, NCPA, jitter, drift, Lyot stop, offsets, sky."""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
import scipy.fft
import scipy.signal

from sim.ephemeris import KECK_LATITUDE_DEG, SIDEREAL_RATE

__all__ = [
    "LYOT_MAX_SHIFT",
    "AOResiduals",
    "Drift",
    "LatticeProcess",
    "LyotStop",
    "OffsetMapping",
    "OffsetSettling",
    "QuasiStaticAberrations",
    "SkyVariation",
    "TipTiltJitter",
    "interp_correlation",
    "parallactic_angle_deg",
]

# Largest Lyot-stop misalignment the simulator accepts, as a fraction of the pupil diameter
# (magnitude of the 2-D shift): 10 % of D, far beyond the 0-4 % the paper studies.
LYOT_MAX_SHIFT = 0.1

# Domain tags keep the random streams of the different classes independent for one seed.
_TAG_AO = 0xA0
_TAG_JITTER = 0x71
_TAG_WALK = 0xD1
_TAG_LYOT = 0x1C
_TAG_JITTER_MEAN = 0x72
_TAG_WALK_TOTAL = 0xD2
_TAG_NCPA_STATIC = 0x5A
_TAG_NCPA_EVOLVING = 0x5B
_TAG_SKY = 0x5C
_TAG_OFFSET = 0x0F



def _index_entropy(k: int) -> int:
    """Map a signed lattice index onto a non-negative SeedSequence entry."""
    return 2 * k if k >= 0 else -2 * k - 1


def _rng(seed: int, tag: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), tag, *(_index_entropy(int(k)) for k in keys)])


class _FromDict:
    """Mixin: build an instance from a mapping of constructor keyword arguments (a TOML table)."""

    @classmethod
    def from_dict(cls, params: Mapping[str, Any]) -> Self:
        """Construct from a dict of keyword arguments (lists become tuples)."""
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
        return cls(**kwargs)


# --------------------------------------------------------------------------------------------
# AO residual phase screens


def interp_correlation(lag_lattice: np.ndarray | float) -> np.ndarray:
    """Temporal correlation of the cos/sin-interpolated lattice process at a lag (lattice units).

    Between lattice times k and k+1 the screen is cos(πu/2)·S_k + sin(πu/2)·S_{k+1} with
    independent unit-variance S_k: stationary variance, correlation averaged over the phase u.
    """
    s = np.atleast_1d(np.abs(np.asarray(lag_lattice, dtype=float)))
    u = (np.arange(4000) + 0.5) / 4000.0
    out = np.zeros_like(s)
    for i, si in enumerate(s):
        if si >= 2.0:
            continue
        v = u + si
        same = v < 1.0
        nxt = (v >= 1.0) & (v < 2.0)
        rho = np.where(same, np.cos(np.pi * si / 2.0), 0.0)
        # t in [k, k+1), t+s in [k+1, k+2): the screens share S_{k+1}.
        rho = np.where(nxt, np.sin(np.pi * u / 2.0) * np.cos(np.pi * (v - 1.0) / 2.0), rho)
        out[i] = rho.mean()
    return out


def _lag_at_inverse_e() -> float:
    grid = np.linspace(0.0, 2.0, 2001)
    rho = interp_correlation(grid)
    i = int(np.argmax(rho < math.exp(-1.0)))
    # linear interpolation between grid[i-1] and grid[i]
    r0, r1 = rho[i - 1], rho[i]
    return float(grid[i - 1] + (r0 - math.exp(-1.0)) / (r0 - r1) * (grid[i] - grid[i - 1]))


# Lag (in lattice spacings) at which interp_correlation falls to 1/e; ≈ 0.94.
_LAG_1E = _lag_at_inverse_e()


def _correlation_integral() -> float:
    grid = np.linspace(0.0, 2.0, 4001)
    return float(2.0 * np.trapezoid(interp_correlation(grid), grid))


# ∫ρ(s) ds over all lags, in lattice spacings (16/π² ≈ 1.62): the process's integral time
# scale. A time average over T ≫ Δ has the variance of T / (that · Δ) independent samples.
_CORRELATION_INTEGRAL = _correlation_integral()


def coherence_time_for_lifetime(lifetime_s: float) -> float:
    """The 1/e coherence time of a lattice process whose integral time scale is lifetime_s.

    The integral time scale τ = ∫ρ(t) dt is what sets averaging: the mean over T ≫ τ of a
    unit-variance process has variance τ/T. AO speckle lifetimes are quoted this way
    (Males et al. 2021), so scenarios give τ and the screens take the matching coherence time.
    """
    if not lifetime_s > 0:
        raise ValueError(f"lifetime_s must be > 0 (got {lifetime_s})")
    return float(lifetime_s) * _LAG_1E / _CORRELATION_INTEGRAL


class LatticeProcess:
    """A stationary Gaussian vector process of unit variance, a deterministic function of (seed, t).

    Independent N(0, 1) vectors L_k sit on a time lattice of spacing Δ; between k·Δ and
    (k+1)·Δ the value is cos(πu/2)·L_k + sin(πu/2)·L_{k+1} (u the fraction of the interval):
    smooth, of constant variance, its correlation 1/e at coherence_time_s and zero beyond 2Δ.
    The rms rate of change is π/(2Δ) per unit of amplitude. O(1) in time and memory.
    """

    def __init__(self, dim: int, coherence_time_s: float, seed: int, tag: int) -> None:
        if dim < 1 or not coherence_time_s > 0:
            raise ValueError("dim must be >= 1 and coherence_time_s > 0")
        self.dim = int(dim)
        self.coherence_time_s = float(coherence_time_s)
        self.spacing_s = self.coherence_time_s / _LAG_1E
        self.seed = int(seed)
        self.tag = int(tag)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    @classmethod
    def with_rate(cls, dim: int, amplitude: float, rate_per_s: float, seed: int,
                  tag: int) -> LatticeProcess:
        """The process whose rms rate of change, times amplitude, is rate_per_s."""
        if not (amplitude > 0 and rate_per_s > 0):
            raise ValueError("amplitude and rate_per_s must be > 0")
        spacing_s = math.pi * amplitude / (2.0 * rate_per_s)
        return cls(dim, spacing_s * _LAG_1E, seed, tag)

    def _node(self, k: int) -> np.ndarray:
        v = self._cache.get(k)
        if v is None:
            v = _rng(self.seed, self.tag, k).standard_normal(self.dim)
            self._cache[k] = v
            while len(self._cache) > 32:
                self._cache.popitem(last=False)
        return v

    def at(self, t_s: float) -> np.ndarray:
        """The (dim,) value at virtual time t_s."""
        x = float(t_s) / self.spacing_s
        k = math.floor(x)
        u = x - k
        return (math.cos(math.pi * u / 2.0) * self._node(k)
                + math.sin(math.pi * u / 2.0) * self._node(k + 1))


class AOResiduals(_FromDict):
    """Time-correlated AO residual phase (rad) over the pupil, scaled to a Maréchal Strehl.

    Spatial model: a von Kármán spectrum, uncorrected beyond the AO control radius
    f_c = n_act / (2 D) (fitting error) and attenuated by (f / f_c)² inside it (servo-lag-like
    residual, scaled by `servo_residual_scale`). The grid is periodic over the pupil diameter
    (the lowest frequency 1/D is nearly fully corrected, so the periodicity is harmless).

    Temporal model, a deterministic function of (seed, t): independent screens S_k sit on a
    time lattice of spacing Δ and the screen at t between k·Δ and (k+1)·Δ is
    cos(πu/2)·S_k + sin(πu/2)·S_{k+1}, u the fraction of the interval. The variance is the same
    at every t and the correlation falls to 1/e at `coherence_time_s` and to zero at 2Δ; its
    integral time scale (`lifetime_s`, what sets averaging) is ≈ 1.73 coherence times. An
    optional wind translates the screens (frozen flow, whole pupil pixels). Piston and tip/tilt
    are removed over the circular pupil; values outside it are 0. The same (seed, t) always
    gives the same screen, whatever the call order. The residual is all fast: the slow,
    non-common-path part is QuasiStaticAberrations'.
    """

    def __init__(
        self,
        pupil_px: int,
        pupil_diameter_m: float = 10.93,
        wavelength_m: float = 3.776e-6,
        *,
        strehl: float = 0.87,
        coherence_time_s: float = 0.1,
        n_act: float = 21.0,
        outer_scale_m: float = 30.0,
        servo_residual_scale: float = 1.0,
        wind_speed_m_s: float = 0.0,
        wind_direction_deg: float = 0.0,
        seed: int = 0,
        cache_size: int = 64,
    ) -> None:
        if not 0.6 <= strehl <= 0.95:
            raise ValueError(f"AO strehl must be within 0.6-0.95 (got {strehl})")
        if int(pupil_px) != pupil_px or pupil_px < 16:
            raise ValueError(f"pupil_px must be an integer >= 16 (got {pupil_px})")
        if pupil_diameter_m <= 0 or wavelength_m <= 0:
            raise ValueError("pupil_diameter_m and wavelength_m must be > 0")
        if coherence_time_s <= 0:
            raise ValueError("coherence_time_s must be > 0 s")
        if n_act <= 0 or outer_scale_m <= 0 or servo_residual_scale < 0:
            raise ValueError("n_act, outer_scale_m must be > 0 and servo_residual_scale >= 0")
        self.pupil_px = int(pupil_px)
        self.pupil_diameter_m = float(pupil_diameter_m)
        self.wavelength_m = float(wavelength_m)
        self.strehl = float(strehl)
        self.coherence_time_s = float(coherence_time_s)
        self.n_act = float(n_act)
        self.outer_scale_m = float(outer_scale_m)
        self.servo_residual_scale = float(servo_residual_scale)
        self.wind_speed_m_s = float(wind_speed_m_s)
        self.wind_direction_deg = float(wind_direction_deg)
        self.seed = int(seed)
        self._cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()

        n = self.pupil_px
        self.pixel_m = self.pupil_diameter_m / n
        # Pixel centres as in hcipy.make_pupil_grid(n, D): symmetric about the pupil centre.
        c = (np.arange(n) - (n - 1) / 2.0) * self.pixel_m
        xx, yy = np.meshgrid(c, c)
        self.pupil_mask = np.hypot(xx, yy) <= self.pupil_diameter_m / 2.0
        # Orthonormal basis of piston, tip, tilt over the pupil (for the projection).
        basis = np.stack([np.ones(n * n), xx.ravel(), yy.ravel()], axis=1)
        basis[~self.pupil_mask.ravel()] = 0.0
        q, _ = np.linalg.qr(basis[self.pupil_mask.ravel()])
        self._ptt_basis = q  # (n_mask, 3)
        self._mask_idx = np.flatnonzero(self.pupil_mask.ravel())

        self.sigma2_rad2 = -math.log(self.strehl)
        fx = scipy.fft.fftfreq(n, d=self.pixel_m)
        fxx, fyy = np.meshgrid(fx, fx)
        f = np.hypot(fxx, fyy)
        psd = (f**2 + 1.0 / self.outer_scale_m**2) ** (-11.0 / 6.0)
        f_c = self.n_act / (2.0 * self.pupil_diameter_m)
        inside = f < f_c
        psd[inside] *= self.servo_residual_scale * (f[inside] / f_c) ** 2
        psd[0, 0] = 0.0
        amp = np.sqrt(psd)
        # Exact expected pupil variance of Re(fft2(w·amp)) after piston/tip/tilt removal, for
        # complex white w with E|w|² = 1: ½ Σ_k amp_k² (1 - Σ_j |<u_j, e_k>|² / N_mask).
        u_full = np.zeros((3, n * n))
        u_full[:, self._mask_idx] = q.T
        proj = np.zeros((n, n))
        for j in range(3):
            proj += np.abs(scipy.fft.fft2(u_full[j].reshape(n, n))) ** 2
        n_mask = self._mask_idx.size
        expected_var = 0.5 * float(np.sum(psd * (1.0 - proj / n_mask)))
        self._amp = (amp * math.sqrt(self.sigma2_rad2 / expected_var)).astype(np.float32)
        self._amp_over_sqrt2 = self._amp / np.float32(math.sqrt(2.0))
        # Lattice spacing so the correlation is 1/e at the coherence time.
        self._spacing_s = self.coherence_time_s / _LAG_1E
        self._variance_map: np.ndarray | None = None

    @property
    def rms_rad(self) -> float:
        """Target residual rms phase over the pupil (rad at the wavelength)."""
        return math.sqrt(self.sigma2_rad2)

    @property
    def lifetime_s(self) -> float:
        """Integral time scale ∫ρ dt (s): a mean over T ≫ it averages T / lifetime_s screens."""
        return self._spacing_s * _CORRELATION_INTEGRAL

    def phase_variance_map(self) -> np.ndarray:
        """Expected residual phase variance (rad²) at each pupil pixel, after the PTT removal.

        Exact for this model: with c the screens' periodic covariance and Q the orthonormal
        piston/tip/tilt basis over the pupil, var(x) = c(0) − 2 Σ_j q_j (C q_j)(x)
        + Σ_jl q_j(x) (QᵀCQ)_jl q_l(x). Larger at the pupil edge than in its centre; its mean
        over the pupil is −ln(strehl). E[e^{iφ(x)}] = exp(−var(x)/2) for these Gaussian screens.
        """
        if self._variance_map is None:
            n = self.pupil_px
            amp2 = self._amp.astype(np.float64) ** 2
            q_full = np.zeros((3, n * n))
            q_full[:, self._mask_idx] = self._ptt_basis.T
            q_full = q_full.reshape(3, n, n)
            # (C f) = ifft2(½ n² amp² · fft2(f)): the covariance of Re(fft2(w·amp)).
            cq = np.real(scipy.fft.ifft2(0.5 * n * n * amp2[None] * scipy.fft.fft2(q_full)))
            c0 = 0.5 * float(amp2.sum())
            gram = np.einsum("jxy,lxy->jl", q_full, cq)
            var = (c0 - 2.0 * np.einsum("jxy,jxy->xy", q_full, cq)
                   + np.einsum("jxy,jl,lxy->xy", q_full, gram, q_full))
            var[~self.pupil_mask] = 0.0
            self._variance_map = np.clip(var, 0.0, None)
            self._variance_map.setflags(write=False)
        return self._variance_map

    @property
    def rms_nm(self) -> float:
        """Target residual rms wavefront error (nm)."""
        return self.rms_rad * self.wavelength_m / (2.0 * math.pi) * 1e9

    def _lattice(self, k: int) -> np.ndarray:
        """Unit-scaled raw screen S_k (periodic, before PTT removal)."""
        key = (0, k // 2)
        pair = self._cache.get(key)
        if pair is None:
            rng = _rng(self.seed, _TAG_AO, 0, k // 2)
            n = self.pupil_px
            # Complex white noise of unit variance per part, by Box–Muller: a Rayleigh modulus
            # and a uniform phase (float32: 3× faster than numpy's normals, ≈ 15 ms a science
            # frame; its tail, cut at 5.8σ, is summed away by the FFT below).
            u = rng.random((2, n, n), dtype=np.float32)
            modulus = np.sqrt(np.float32(-2.0) * np.log1p(-u[0]))
            modulus *= self._amp_over_sqrt2
            phase = u[1]
            phase *= np.float32(2.0 * math.pi)
            w = np.empty((n, n), dtype=np.complex64)
            np.multiply(modulus, np.cos(phase), out=w.real)
            np.multiply(modulus, np.sin(phase), out=w.imag)
            # Real and imaginary parts of one complex FFT are two independent real screens.
            z = scipy.fft.fft2(w, workers=1, overwrite_x=True)
            pair = (np.ascontiguousarray(z.real), np.ascontiguousarray(z.imag))
            self._cache[key] = pair
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return pair[k % 2]

    def _remove_ptt(self, screen: np.ndarray) -> np.ndarray:
        flat = screen.ravel()
        vals = flat[self._mask_idx].astype(np.float64)
        vals -= self._ptt_basis @ (self._ptt_basis.T @ vals)
        out = np.zeros(self.pupil_px * self.pupil_px)
        out[self._mask_idx] = vals
        return out.reshape(self.pupil_px, self.pupil_px)

    def screen_at(self, t_s: float) -> np.ndarray:
        """Residual phase (rad) at virtual time t_s, shape (pupil_px, pupil_px)."""
        x = t_s / self._spacing_s
        k = math.floor(x)
        u = x - k
        s = (math.cos(math.pi * u / 2.0) * self._lattice(k)
             + math.sin(math.pi * u / 2.0) * self._lattice(k + 1))
        if self.wind_speed_m_s != 0.0:
            shift_m = self.wind_speed_m_s * t_s
            ang = math.radians(self.wind_direction_deg)
            sx = round(shift_m * math.cos(ang) / self.pixel_m)
            sy = round(shift_m * math.sin(ang) / self.pixel_m)
            s = np.roll(s, (sy % self.pupil_px, sx % self.pupil_px), axis=(0, 1))
        return self._remove_ptt(s)

    def sample_times(self, t_start_s: float, duration_s: float, n: int) -> np.ndarray:
        """The n instants screens() samples: the mid-points of n equal slices of the interval."""
        return t_start_s + (np.arange(n) + 0.5) * (duration_s / n)

    def screens(self, t_start_s: float, duration_s: float, n: int) -> np.ndarray:
        """(n, pupil_px, pupil_px) residual phase (rad) sampled through [t_start, t_start + dur]."""
        if n < 1:
            raise ValueError(f"n must be >= 1 (got {n})")
        if duration_s < 0:
            raise ValueError(f"duration_s must be >= 0 (got {duration_s})")
        times = self.sample_times(t_start_s, duration_s, n)
        return np.stack([self.screen_at(float(t)) for t in times])


# --------------------------------------------------------------------------------------------
# Fast tip-tilt jitter


class TipTiltJitter(_FromDict):
    """Fast tip-tilt jitter: a 2-axis Ornstein-Uhlenbeck process (mas), averaged by exposures.

    The process is sampled on a lattice of τ_c/4 in independent blocks (seeded by block index),
    so any window's mean is a deterministic function of (seed, t). The mean over an exposure of
    T ≫ τ_c has an rms per axis of ≈ σ·sqrt(2 τ_c / T). Blocks restart from a fresh stationary
    draw every `block_steps` samples; the break in correlation there is harmless for τ_c ≪ T.
    A window spanning more than two blocks takes the whole blocks inside it from the exact
    distribution of a block mean (drawn per block, seeded) rather than from their samples, so
    the cost stays bounded whatever the exposure length.
    """

    def __init__(
        self,
        *,
        rms_mas: float = 3.0,
        coherence_time_s: float = 0.01,
        seed: int = 0,
        block_steps: int = 8192,
    ) -> None:
        if rms_mas < 0 or coherence_time_s <= 0:
            raise ValueError("rms_mas must be >= 0 and coherence_time_s > 0")
        self.rms_mas = float(rms_mas)
        self.coherence_time_s = float(coherence_time_s)
        self.seed = int(seed)
        self.dt_s = self.coherence_time_s / 4.0
        self.block_steps = int(block_steps)
        self._rho = math.exp(-self.dt_s / self.coherence_time_s)
        self._blocks: OrderedDict[int, np.ndarray] = OrderedDict()
        self._mean_chunks: OrderedDict[int, np.ndarray] = OrderedDict()

    def _block(self, b: int) -> np.ndarray:
        blk = self._blocks.get(b)
        if blk is None:
            rng = _rng(self.seed, _TAG_JITTER, b)
            rho = self._rho
            e = rng.standard_normal((self.block_steps, 2))
            e[1:] *= math.sqrt(1.0 - rho * rho)
            # x_i = rho·x_{i-1} + e_i: an AR(1) filter (exact OU discretisation)
            blk = scipy.signal.lfilter([1.0], [1.0, -rho], e, axis=0) * self.rms_mas
            self._blocks[b] = blk
            while len(self._blocks) > 16:
                self._blocks.popitem(last=False)
        return blk

    def _samples(self, i0: int, i1: int) -> np.ndarray:
        """Lattice samples with indices i0 … i1-1, shape (i1-i0, 2)."""
        parts = []
        i = i0
        while i < i1:
            b = i // self.block_steps
            lo = i - b * self.block_steps
            hi = min(self.block_steps, i1 - b * self.block_steps)
            parts.append(self._block(b)[lo:hi])
            i = b * self.block_steps + hi
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def block_mean_rms_mas(self) -> float:
        """Per-axis rms of the mean of one whole block of stationary AR(1) samples."""
        n, rho = self.block_steps, self._rho
        var_sum = n * (1 + rho) / (1 - rho) - 2 * rho * (1 - rho**n) / (1 - rho) ** 2
        return self.rms_mas * math.sqrt(var_sum) / n

    def _block_means_sum(self, b0: int, b1: int) -> np.ndarray:
        """Sum of the means of whole blocks b0 … b1-1, each drawn from its exact distribution."""
        total = np.zeros(2)
        chunk = 1024
        sd = self.block_mean_rms_mas()
        for c in range(b0 // chunk, (b1 - 1) // chunk + 1):
            means = self._mean_chunks.get(c)
            if means is None:
                means = _rng(self.seed, _TAG_JITTER_MEAN, c).standard_normal((chunk, 2)) * sd
                self._mean_chunks[c] = means
                while len(self._mean_chunks) > 8:
                    self._mean_chunks.popitem(last=False)
            lo = max(b0, c * chunk) - c * chunk
            hi = min(b1, (c + 1) * chunk) - c * chunk
            total += means[lo:hi].sum(axis=0)
        return total

    def position_mas(self, t_s: float) -> tuple[float, float]:
        """Instantaneous jitter (nearest lattice sample), mas."""
        i = round(t_s / self.dt_s)
        x = self._samples(i, i + 1)[0]
        return float(x[0]), float(x[1])

    def mean_over(self, t_start_s: float, duration_s: float) -> tuple[float, float]:
        """Mean jitter (dx_mas, dy_mas) over [t_start, t_start + duration]."""
        if self.rms_mas == 0.0:
            return 0.0, 0.0
        i0 = math.ceil(t_start_s / self.dt_s - 0.5)
        i1 = math.ceil((t_start_s + duration_s) / self.dt_s - 0.5)
        if i1 <= i0:
            return self.position_mas(t_start_s + duration_s / 2.0)
        bs = self.block_steps
        b_first, b_last = -(-i0 // bs), i1 // bs   # whole blocks [b_first, b_last)
        if b_last - b_first <= 2:
            m = self._samples(i0, i1).mean(axis=0)
            return float(m[0]), float(m[1])
        head = self._samples(i0, b_first * bs).sum(axis=0)
        tail = self._samples(b_last * bs, i1).sum(axis=0)
        whole = self._block_means_sum(b_first, b_last) * bs
        m = (head + whole + tail) / (i1 - i0)
        return float(m[0]), float(m[1])

    def samples_mas(self, t_start_s: float, duration_s: float, n: int) -> np.ndarray:
        """(n, 2) means over n equal slices of the exposure (e.g. one per AO screen), mas."""
        step = duration_s / n
        return np.array([self.mean_over(t_start_s + i * step, step) for i in range(n)])

    def expected_mean_rms_mas(self, duration_s: float) -> float:
        """Per-axis rms of the exposure mean for an OU process: σ·sqrt(2x(1 - (1-e^-1/x)x)) ."""
        if duration_s <= 0:
            return self.rms_mas
        x = self.coherence_time_s / duration_s
        return self.rms_mas * math.sqrt(2.0 * x * (1.0 - x * (1.0 - math.exp(-1.0 / x))))


# --------------------------------------------------------------------------------------------
# Slow drift


def parallactic_angle_deg(hour_angle_h: np.ndarray | float, dec_deg: float,
                          latitude_deg: float = KECK_LATITUDE_DEG) -> np.ndarray:
    """Parallactic angle (deg) of a target at hour angle H (hours), closed form."""
    h = np.radians(np.asarray(hour_angle_h, dtype=float) * 15.0)
    d = math.radians(dec_deg)
    phi = math.radians(latitude_deg)
    return np.degrees(np.arctan2(np.sin(h), math.tan(phi) * math.cos(d) - math.sin(d) * np.cos(h)))


class Drift(_FromDict):
    """Slow pointing drift (mas, detector x/y): linear + random walk + a pupil-rotation term.

    offset_mas(t) = rate·t·(cos θ, sin θ) + W(t) + [R(q(t)) - R(q(0))]·v, zero at t = 0, where
    W is a 2-D random walk (mas/√min, lattice of `walk_step_s`, linearly interpolated) and v a
    fixed offset vector that turns with the parallactic angle q of the target (pupil tracking:
    rotating optics carry a decentre). q comes from dec, site latitude and the hour angle at
    t = 0 (hour_angle_start_h), advancing at the sidereal rate. Deterministic for (seed, t).
    """

    def __init__(
        self,
        *,
        rate_mas_per_min: float = 2.7,
        direction_deg: float = 30.0,
        random_walk_mas_per_sqrt_min: float = 0.5,
        rotation_offset_mas: float = 2.0,
        rotation_offset_angle_deg: float = 0.0,
        dec_deg: float = 21.134,
        latitude_deg: float = KECK_LATITUDE_DEG,
        hour_angle_start_h: float = -1.0,
        walk_step_s: float = 1.0,
        seed: int = 0,
    ) -> None:
        if random_walk_mas_per_sqrt_min < 0 or rotation_offset_mas < 0:
            raise ValueError("random_walk_mas_per_sqrt_min and rotation_offset_mas must be >= 0")
        if walk_step_s <= 0:
            raise ValueError("walk_step_s must be > 0")
        if not -90.0 <= dec_deg <= 90.0 or not -90.0 <= latitude_deg <= 90.0:
            raise ValueError("dec_deg and latitude_deg must be within -90..90")
        self.rate_mas_per_min = float(rate_mas_per_min)
        self.direction_deg = float(direction_deg)
        self.random_walk_mas_per_sqrt_min = float(random_walk_mas_per_sqrt_min)
        self.rotation_offset_mas = float(rotation_offset_mas)
        self.rotation_offset_angle_deg = float(rotation_offset_angle_deg)
        self.dec_deg = float(dec_deg)
        self.latitude_deg = float(latitude_deg)
        self.hour_angle_start_h = float(hour_angle_start_h)
        self.walk_step_s = float(walk_step_s)
        self.seed = int(seed)
        self._block_steps = 4096
        # cumulative walk through one block, per direction (+1 future, -1 past), LRU
        self._walk_blocks: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        # per chunk of 1024 blocks: the blocks' totals and the walk at the chunk's start
        self._walk_chunks: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._q0 = float(parallactic_angle_deg(self.hour_angle_start_h, dec_deg, latitude_deg))

    def hour_angle_h(self, t_s: float) -> float:
        """Hour angle (h) of the target at virtual time t_s."""
        return self.hour_angle_start_h + t_s / 3600.0 * SIDEREAL_RATE

    def parallactic_angle_deg(self, t_s: float) -> float:
        """Parallactic angle (deg) at virtual time t_s."""
        return float(parallactic_angle_deg(self.hour_angle_h(t_s), self.dec_deg,
                                           self.latitude_deg))

    def _step_sigma_mas(self) -> float:
        return self.random_walk_mas_per_sqrt_min * math.sqrt(self.walk_step_s / 60.0)

    def _chunk(self, sign: int, c: int) -> tuple[np.ndarray, np.ndarray]:
        """(totals of its 1024 blocks (1024, 2), walk at its start (2,)) of chunk c."""
        key = (sign, c)
        got = self._walk_chunks.get(key)
        if got is None:
            start = np.zeros(2)
            if c > 0:
                prev_totals, prev_start = self._chunk(sign, c - 1)
                start = prev_start + prev_totals.sum(axis=0)
            sd = self._step_sigma_mas() * math.sqrt(self._block_steps)
            totals = _rng(self.seed, _TAG_WALK_TOTAL, sign, c).standard_normal((1024, 2)) * sd
            got = (totals, start)
            self._walk_chunks[key] = got
        return got

    def _walk_block(self, sign: int, b: int) -> np.ndarray:
        """Cumulative walk at lattice points b·B … (b+1)·B (inclusive), shape (B+1, 2).

        A block's total comes from its chunk (the sum of B steps has an exact normal law), and
        its steps are drawn and then shifted by a common amount so that they add up to it: for
        iid Gaussian steps that is exactly the law of the steps given their sum (a bridge).
        So reaching any time costs O(1) blocks, not all those before it.
        """
        key = (sign, b)
        blk = self._walk_blocks.get(key)
        if blk is not None:
            self._walk_blocks.move_to_end(key)
            return blk
        c, j = divmod(b, 1024)
        totals, chunk_start = self._chunk(sign, c)
        start = chunk_start + totals[:j].sum(axis=0)
        rng = _rng(self.seed, _TAG_WALK, sign, b)
        steps = rng.standard_normal((self._block_steps, 2)) * self._step_sigma_mas()
        steps += (totals[j] - steps.sum(axis=0)) / self._block_steps
        blk = np.vstack([start, start + np.cumsum(steps, axis=0)])
        self._walk_blocks[key] = blk
        while len(self._walk_blocks) > 8:
            self._walk_blocks.popitem(last=False)
        return blk

    def random_walk_mas(self, t_s: float) -> tuple[float, float]:
        """The random-walk term alone at t_s (mas); W(0) = 0."""
        if self.random_walk_mas_per_sqrt_min == 0.0:
            return 0.0, 0.0
        sign = 1 if t_s >= 0 else -1
        x = abs(t_s) / self.walk_step_s
        i = math.floor(x)
        frac = x - i
        b, j = divmod(i, self._block_steps)
        blk = self._walk_block(sign, b)
        w = blk[j] * (1.0 - frac) + blk[j + 1] * frac
        return float(w[0]), float(w[1])

    def linear_mas(self, t_s: float) -> tuple[float, float]:
        """The linear term alone at t_s (mas)."""
        d = self.rate_mas_per_min * t_s / 60.0
        a = math.radians(self.direction_deg)
        return d * math.cos(a), d * math.sin(a)

    def rotation_mas(self, t_s: float) -> tuple[float, float]:
        """The pupil-rotation term alone at t_s (mas): [R(q(t)) - R(q(0))]·v."""
        if self.rotation_offset_mas == 0.0:
            return 0.0, 0.0
        a0 = math.radians(self.rotation_offset_angle_deg + self._q0)
        a1 = math.radians(self.rotation_offset_angle_deg + self.parallactic_angle_deg(t_s))
        r = self.rotation_offset_mas
        return r * (math.cos(a1) - math.cos(a0)), r * (math.sin(a1) - math.sin(a0))

    def offset_mas(self, t_s: float) -> tuple[float, float]:
        """Total drift (dx_mas, dy_mas) at virtual time t_s; (0, 0) at t = 0."""
        lx, ly = self.linear_mas(t_s)
        wx, wy = self.random_walk_mas(t_s)
        rx, ry = self.rotation_mas(t_s)
        return lx + wx + rx, ly + wy + ry

    def mean_offset_mas(self, t_start_s: float, duration_s: float,
                        n: int = 8) -> tuple[float, float]:
        """Mean drift over an exposure (mid-point rule on n slices), mas."""
        ts = t_start_s + (np.arange(n) + 0.5) * duration_s / n
        xy = np.array([self.offset_mas(float(t)) for t in ts])
        return float(xy[:, 0].mean()), float(xy[:, 1].mean())


# --------------------------------------------------------------------------------------------
# Lyot stop


@dataclass(frozen=True)
class LyotState:
    """One Lyot-stop position: shift as a fraction of the pupil diameter, rotation in degrees."""

    t_s: float
    shift: tuple[float, float]
    rotation_deg: float


class LyotStop(_FromDict):
    """Lyot-stop misalignment over time; `step` re-seats it when "the wheel moves".

    A random step adds a Gaussian (step_rms per axis, fraction of D) to the shift in force at
    that time and keeps its magnitude ≤ max_shift; the k-th random step is seeded by (seed, k).
    Steps may be given in any order (scheduled ones ahead of live ones): the history is kept
    sorted by time, and a step at the same time as an earlier one supersedes it.
    """

    def __init__(
        self,
        *,
        shift_x: float = 0.0,
        shift_y: float = 0.0,
        rotation_deg: float = 0.0,
        step_rms: float = 0.01,
        max_shift: float = 0.04,
        seed: int = 0,
    ) -> None:
        if max_shift < 0 or step_rms < 0:
            raise ValueError("step_rms and max_shift must be >= 0")
        if math.hypot(shift_x, shift_y) > max_shift + 1e-12:
            raise ValueError(
                f"Lyot shift |({shift_x}, {shift_y})| exceeds max_shift {max_shift} (fraction of D)"
            )
        self.step_rms = float(step_rms)
        self.max_shift = float(max_shift)
        self.seed = int(seed)
        self._n_random = 0
        self.history: list[LyotState] = [
            LyotState(float("-inf"), (float(shift_x), float(shift_y)), float(rotation_deg))
        ]

    @property
    def shift(self) -> tuple[float, float]:
        """Latest shift (dx, dy) as a fraction of the pupil diameter."""
        return self.history[-1].shift

    @property
    def rotation_deg(self) -> float:
        """Latest rotation (deg)."""
        return self.history[-1].rotation_deg

    def state_at(self, t_s: float) -> LyotState:
        """The Lyot state in force at virtual time t_s."""
        for st in reversed(self.history):
            if st.t_s <= t_s:
                return st
        return self.history[0]

    def shift_at(self, t_s: float) -> tuple[float, float]:
        """Shift (fraction of D) in force at t_s."""
        return self.state_at(t_s).shift

    def step(self, t_s: float, shift: tuple[float, float] | None = None,
             rotation_deg: float | None = None) -> LyotState:
        """The wheel moves at t_s: set the given shift, or draw a random step; returns the state."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite (got {t_s})")
        current = self.state_at(t_s)
        if shift is None:
            rng = _rng(self.seed, _TAG_LYOT, self._n_random)
            self._n_random += 1
            new = np.asarray(current.shift) + rng.normal(0.0, self.step_rms, 2)
            mag = float(np.hypot(*new))
            if mag > self.max_shift:
                new *= self.max_shift / mag
            shift = (float(new[0]), float(new[1]))
        elif (not all(math.isfinite(v) for v in shift)
              or math.hypot(*shift) > self.max_shift + 1e-12):
            raise ValueError(f"Lyot shift {shift} exceeds max_shift {self.max_shift} (fraction "
                             "of D) or is not finite")
        st = LyotState(float(t_s), (float(shift[0]), float(shift[1])),
                       current.rotation_deg if rotation_deg is None else float(rotation_deg))
        # Insert after every state at or before t_s: the newest word at a time wins.
        i = len(self.history)
        while i > 1 and self.history[i - 1].t_s > t_s:
            i -= 1
        self.history.insert(i, st)
        return st


# --------------------------------------------------------------------------------------------
# Offset mapping


class OffsetMapping(_FromDict):
    """Imperfect mapping from commanded offsets (detector px) to star motion (detector px).

    star = (1 + scale_error) · R(rotation_deg) · F · command, F = diag(1, -1) when flip (the
    y axis mirrored), else identity. inverse() undoes it exactly.
    """

    def __init__(self, *, rotation_deg: float = 1.0, scale_error: float = 0.01,
                 flip: bool = False) -> None:
        if scale_error <= -1.0:
            raise ValueError(f"scale_error must be > -1 (got {scale_error})")
        self.rotation_deg = float(rotation_deg)
        self.scale_error = float(scale_error)
        self.flip = bool(flip)
        a = math.radians(self.rotation_deg)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        f = np.diag([1.0, -1.0]) if self.flip else np.eye(2)
        self.matrix = (1.0 + self.scale_error) * rot @ f
        self.inverse_matrix = np.linalg.inv(self.matrix)

    def apply(self, dx_px: Any, dy_px: Any) -> tuple[Any, Any]:
        """Star motion (dx_px, dy_px) produced by a commanded offset (scalars or arrays)."""
        m = self.matrix
        return m[0, 0] * dx_px + m[0, 1] * dy_px, m[1, 0] * dx_px + m[1, 1] * dy_px

    def inverse(self, dx_px: Any, dy_px: Any) -> tuple[Any, Any]:
        """The command that produces a given star motion."""
        m = self.inverse_matrix
        return m[0, 0] * dx_px + m[0, 1] * dy_px, m[1, 0] * dx_px + m[1, 1] * dy_px


# --------------------------------------------------------------------------------------------
# Offset settling


class OffsetSettling(_FromDict):
    """How a telescope offset reaches its target: the step response of an underdamped servo.

    A move of size d made at t = 0 has d·(1 − r(t)) done at t, with r = 1 before the move and
    r(t) = e^{−σt}(cos ω_d t + (σ/ω_d) sin ω_d t) after it: a first overshoot of `overshoot`
    (a fraction of the move) at t = π/ω_d, then a wobble that decays so that its envelope is
    `tolerance` of the move at `settle_s` (the settle time the telescope reports). With
    overshoot 0 the move is instantaneous (the ideal telescope).
    """

    def __init__(self, *, overshoot: float = 0.0, settle_s: float = 3.0,
                 tolerance: float = 0.01) -> None:
        if not 0.0 <= overshoot < 1.0:
            raise ValueError(f"overshoot must be within [0, 1) (got {overshoot})")
        if not settle_s > 0 or not 0.0 < tolerance < 1.0:
            raise ValueError("settle_s must be > 0 and tolerance within (0, 1)")
        self.overshoot = float(overshoot)
        self.settle_s = float(settle_s)
        self.tolerance = float(tolerance)
        if self.overshoot > 0.0:
            ln_os = math.log(self.overshoot)
            zeta = -ln_os / math.sqrt(math.pi**2 + ln_os**2)
            root = math.sqrt(1.0 - zeta * zeta)
            self.decay_per_s = math.log(1.0 / (self.tolerance * root)) / self.settle_s
            self.omega_rad_s = self.decay_per_s * root / zeta
        else:
            self.decay_per_s = math.inf
            self.omega_rad_s = 0.0

    def remaining(self, t_since_s: float) -> float:
        """Fraction of a move still to be done t_since_s after it was commanded."""
        if t_since_s < 0:
            return 1.0
        if self.overshoot == 0.0:
            return 0.0
        s, w = self.decay_per_s, self.omega_rad_s
        return math.exp(-s * t_since_s) * (math.cos(w * t_since_s)
                                           + s / w * math.sin(w * t_since_s))

    def _integral(self, t: float) -> float:
        """∫₀ᵗ r for t ≥ 0 (closed form)."""
        if self.overshoot == 0.0:
            return 0.0
        s, w = self.decay_per_s, self.omega_rad_s

        def prim(x: float) -> float:
            return math.exp(-s * x) * ((w - s * s / w) * math.sin(w * x)
                                       - 2.0 * s * math.cos(w * x)) / (s * s + w * w)

        return prim(t) - prim(0.0)

    def mean_remaining(self, t0_since_s: float, t1_since_s: float) -> float:
        """Mean of remaining() over [t0, t1] (times since the move), exact."""
        if t1_since_s <= t0_since_s:
            return self.remaining(t0_since_s)
        before = max(0.0, min(t1_since_s, 0.0) - t0_since_s)     # part before the move: r = 1
        a, b = max(t0_since_s, 0.0), max(t1_since_s, 0.0)
        after = self._integral(b) - self._integral(a) if b > a else 0.0
        return (before + after) / (t1_since_s - t0_since_s)


# --------------------------------------------------------------------------------------------
# Quasi-static non-common-path aberrations


def noll_radial_order(j: int) -> int:
    """Radial order n of the Noll-indexed Zernike j (j = 1 is piston)."""
    if j < 1:
        raise ValueError(f"Noll index must be >= 1 (got {j})")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    return n


class QuasiStaticAberrations(_FromDict):
    """Non-common-path aberrations: a static part and a part that evolves over minutes (nm rms).

    Both live on the Noll Zernikes of radial order 2 … max_radial_order (tip-tilt and piston
    never; `exclude_noll`, by default coma, left to the scenario's explicit aberrations), with
    a power-law spectrum: the variance of a mode of radial order n ∝ n^(−power_law_index)
    (a PSD ∝ f^−β spreads its variance so over Zernike orders). The static coefficients are
    one seeded draw scaled to exactly static_rms_nm. The evolving part is a LatticeProcess per
    mode, of expected rms evolving_rms_nm, whose rms rate of change is evolving_rate_nm_per_s
    (the quasi-linear decorrelation measured on NCPA): it does not average within a frame.
    """

    def __init__(self, *, static_rms_nm: float = 0.0, evolving_rms_nm: float = 0.0,
                 evolving_rate_nm_per_s: float = 3e-3, max_radial_order: int = 10,
                 power_law_index: float = 2.0, exclude_noll: tuple[int, ...] = (7, 8),
                 seed: int = 0) -> None:
        if static_rms_nm < 0 or evolving_rms_nm < 0 or not evolving_rate_nm_per_s > 0:
            raise ValueError("rms values must be >= 0 and the evolving rate > 0")
        if max_radial_order < 2:
            raise ValueError(f"max_radial_order must be >= 2 (got {max_radial_order})")
        self.static_rms_nm = float(static_rms_nm)
        self.evolving_rms_nm = float(evolving_rms_nm)
        self.evolving_rate_nm_per_s = float(evolving_rate_nm_per_s)
        self.power_law_index = float(power_law_index)
        j_max = (max_radial_order + 1) * (max_radial_order + 2) // 2
        skip = {1, 2, 3, *(int(j) for j in exclude_noll)}
        self.noll = np.array([j for j in range(4, j_max + 1) if j not in skip], dtype=int)
        orders = np.array([noll_radial_order(int(j)) for j in self.noll], dtype=float)
        w = orders ** (-self.power_law_index / 2.0)
        self.weights = w / math.sqrt(float(np.sum(w * w)))   # Σ w² = 1
        static = _rng(seed, _TAG_NCPA_STATIC).standard_normal(self.noll.size) * self.weights
        norm = math.sqrt(float(np.sum(static * static))) or 1.0
        self.static_nm = static / norm * self.static_rms_nm
        self._evolving = (LatticeProcess.with_rate(self.noll.size, self.evolving_rms_nm,
                                                   self.evolving_rate_nm_per_s, seed,
                                                   _TAG_NCPA_EVOLVING)
                          if self.evolving_rms_nm > 0 else None)

    def coefficients_nm(self, t_s: float) -> np.ndarray:
        """(n_modes,) Noll coefficients (nm rms) at virtual time t_s, in the order of self.noll."""
        if self._evolving is None:
            return self.static_nm.copy()
        return self.static_nm + self.evolving_rms_nm * self.weights * self._evolving.at(t_s)

    def as_noll_dict(self, t_s: float) -> dict[str, float]:
        """The coefficients at t_s as {"nollJ": nm}, the form sim.optics.set_aberrations takes."""
        c = self.coefficients_nm(t_s)
        return {f"noll{int(j)}": float(v) for j, v in zip(self.noll, c, strict=True) if v != 0.0}

    def rms_nm(self, t_s: float) -> float:
        """Total wavefront rms (nm) of the NCPA at t_s."""
        return float(np.sqrt(np.sum(self.coefficients_nm(t_s) ** 2)))


# --------------------------------------------------------------------------------------------
# Thermal sky


class SkyVariation(_FromDict):
    """The thermal sky's relative level and gradient over time (seeded, O(1) in time).

    level(t) = 1 + level_rms·X₀(t); the gradient (gx, gy) = gradient_rms·(X₁, X₂)(t) is the
    relative change of the level from the detector centre to its edge along x and y; X a
    unit-variance LatticeProcess with coherence_time_s. A sky frame taken minutes before a
    science frame therefore differs from its sky by a few per cent and a faint tilt.
    """

    def __init__(self, *, level_rms: float = 0.0, gradient_rms: float = 0.0,
                 coherence_time_s: float = 60.0, seed: int = 0) -> None:
        if level_rms < 0 or gradient_rms < 0 or not coherence_time_s > 0:
            raise ValueError("level_rms and gradient_rms must be >= 0, coherence_time_s > 0")
        self.level_rms = float(level_rms)
        self.gradient_rms = float(gradient_rms)
        self._process = LatticeProcess(3, coherence_time_s, seed, _TAG_SKY)

    def state(self, t_s: float) -> tuple[float, float, float]:
        """(level, gx, gy) at virtual time t_s; (1, 0, 0) when the sky is steady."""
        if self.level_rms == 0.0 and self.gradient_rms == 0.0:
            return 1.0, 0.0, 0.0
        x = self._process.at(t_s)
        # A level can never go negative: clip far in the tail (σ is a few per cent).
        return (max(0.05, 1.0 + self.level_rms * float(x[0])),
                self.gradient_rms * float(x[1]), self.gradient_rms * float(x[2]))
