"""NIRC2 at L′: star photon rate, sky and vortex glow, photon and read noise, coadds, saturation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Self

import numpy as np

from instruments.camera import CameraLimits, centered_origin
from instruments.nirc2 import FULL_FRAME_PX, NOMINAL_VORTEX_CENTER_PX

__all__ = [
    "Detector",
    "DetectorConfig",
    "star_photon_rate",
    "subarray_origin",
]

_H_CGS = 6.62607015e-27  # erg s
# Above this many Poisson draws a frame's near-saturation pixels are summed over their coadds
# in closed form (Detector._sum_of_clipped_coadds) instead of coadd by coadd.
_MAX_PER_COADD_DRAWS = 20_000_000
# A linear pixel collecting at least this many e⁻ over a frame reads one normal draw of the
# Poisson charge's and the read noise's summed mean and variance: its skewness is then below
# 1/√10⁴ = 0.01, and its law within 10⁻³ of the Poisson's at every quantile (the read noise
# narrows that further).  Fewer e⁻ (dead pixels, the shortest frames) are drawn from Poisson.
_NORMAL_MIN_E = 1.0e4
_EXACT_CHUNK = 1 << 18   # pixels read exactly at a time (a frame full of them: bounded memory)
_C_CGS = 2.99792458e10  # cm / s


def star_photon_rate(
    lp_mag: float,
    throughput: float = 0.3,
    *,
    zero_point_erg_cm2_s_um: float = 5.34e-8,
    wavelength_um: float = 3.776,
    bandwidth_um: float = 0.7,
    area_m2: float = 76.0,
) -> float:
    """Detected photo-electrons per second from a star of L′ magnitude lp_mag (whole PSF)."""
    if not 0.0 < throughput <= 1.0:
        raise ValueError(f"throughput must be within (0, 1] (got {throughput})")
    flux = zero_point_erg_cm2_s_um * 10.0 ** (-0.4 * lp_mag) * bandwidth_um  # erg / cm² / s
    photon_erg = _H_CGS * _C_CGS / (wavelength_um * 1e-4)
    return flux * area_m2 * 1e4 / photon_erg * throughput


def subarray_origin(size: int, full_frame_px: int = FULL_FRAME_PX,
                    center_px: tuple[float, float] | None = None) -> tuple[int, int]:
    """Full-frame origin (x0, y0) of a size-px sub-array, centred on the detector by default."""
    return centered_origin(size, center_px, full_frame_px=full_frame_px)


@dataclass(frozen=True)
class DetectorConfig:
    """NIRC2 detector numbers (defaults: PHYSICS.md). Build from a TOML table with from_dict."""

    gain_e_per_dn: float = 4.0
    read_noise_e: float = 80.0          # CDS (one read pair), per coadd
    mcds_reads: int = 8                 # read pairs for sampmode 3/4 (noise / sqrt(reads))
    dark_e_per_s: float = 0.05
    sky_e_per_s_px: float = 3.0e4
    saturation_dn: float = 10000.0      # per coadd: a coadd never reads more
    linear_limit_dn: float = 8000.0     # exactly linear below this (per coadd; keep < 8000 DN)
    nonlinearity_at_saturation: float = 0.03  # fractional deficit at saturation_dn (quadratic)
    full_frame_px: int = FULL_FRAME_PX
    glow_sigma_px: float = 12.0         # vortex-centre glow: Gaussian sigma
    glow_contrast: float = 0.03         # peak of the glow relative to the sky level
    glow_center_full_px: tuple[float, float] = NOMINAL_VORTEX_CENTER_PX
    bad_pixel_fraction: float = 0.002   # hot + dead
    hot_fraction: float = 0.5           # of the bad pixels, the hot ones
    hot_rate_min_e_per_s: float = 1.0e5
    hot_rate_max_e_per_s: float = 1.0e7
    dead_response: float = 0.0          # response of dead pixels (0: they read only noise)
    prnu_rms: float = 0.0               # pixel response non-uniformity (0: flat-fielded)
    seed: int = 0
    # sub-arrays, ITIME range per sub-array, coadds, sampling modes (the simulator's config)
    limits: CameraLimits = field(default_factory=CameraLimits)

    def __post_init__(self) -> None:
        object.__setattr__(self, "glow_center_full_px",
                           tuple(float(v) for v in self.glow_center_full_px))
        if self.gain_e_per_dn <= 0:
            raise ValueError(f"gain_e_per_dn must be > 0 (got {self.gain_e_per_dn})")
        if self.read_noise_e < 0 or self.dark_e_per_s < 0 or self.sky_e_per_s_px < 0:
            raise ValueError("read_noise_e, dark_e_per_s and sky_e_per_s_px must be >= 0")
        if self.mcds_reads < 1:
            raise ValueError(f"mcds_reads must be >= 1 (got {self.mcds_reads})")
        if not 0 < self.linear_limit_dn < self.saturation_dn:
            raise ValueError("need 0 < linear_limit_dn < saturation_dn")
        span = self.saturation_dn - self.linear_limit_dn
        if not 0.0 <= self.nonlinearity_at_saturation <= span / (4.0 * self.saturation_dn):
            raise ValueError(
                "nonlinearity_at_saturation must be within 0 and "
                f"{span / (4.0 * self.saturation_dn):.3g} for a monotonic response"
            )
        if not 0.0 <= self.bad_pixel_fraction <= 0.1 or not 0.0 <= self.hot_fraction <= 1.0:
            raise ValueError("bad_pixel_fraction must be within 0-0.1, hot_fraction within 0-1")
        if self.full_frame_px not in self.limits.subarrays_px:
            raise ValueError(f"full_frame_px must be one of {list(self.limits.subarrays_px)}")
        if self.glow_sigma_px <= 0 or self.glow_contrast < 0:
            raise ValueError("glow_sigma_px must be > 0 and glow_contrast >= 0")

    @classmethod
    def from_dict(cls, params: Mapping[str, Any]) -> Self:
        """Build from a mapping (e.g. a TOML table); unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(params) - known
        if unknown:
            raise ValueError(
                f"unknown detector settings {sorted(unknown)}; allowed {sorted(known)}"
            )
        return cls(**dict(params))


class Detector:
    """The NIRC2 InSb array: reads an expected photo-electron rate into a coadded DN frame.

    Per coadd the pixel collects Poisson(rate·itime) electrons (rate = response·(sky + star)
    + dark + hot-pixel current), the charge is converted to DN (gain) and bent by the
    non-linearity f(x) = x - δ·sat·((x - x_lin)/(sat - x_lin))² above x_lin, clipped at
    saturation_dn; read noise (read_noise_e / sqrt(read pairs)) is added per coadd; coadds are
    summed (NIRC2 returns the sum). The sum is drawn in closed form, whatever the coadds: a
    pixel whose per-coadd level stays below x_lin and that collects ≥ _NORMAL_MIN_E over the
    frame (nearly all of them) reads one normal draw of the summed Poisson and read-noise
    mean and variance; the others (_read_exact) one Poisson draw of the summed mean plus one
    Gaussian of sqrt(N)·σ of read noise, the non-linearity applied to the coadd-mean level
    between x_lin and saturation, coadd-by-coadd draws where some coadds may clip, and
    coadds·saturation_dn where all do.
    """

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        c = self.config
        n = c.full_frame_px
        rng = np.random.default_rng([c.seed, 0xDE7])
        u = rng.random((n, n))
        bad = u < c.bad_pixel_fraction
        hot = u < c.bad_pixel_fraction * c.hot_fraction
        self._hot = hot
        self._dead = bad & ~hot
        self._bad = bad
        lo, hi = math.log(c.hot_rate_min_e_per_s), math.log(c.hot_rate_max_e_per_s)
        self._extra_rate = np.zeros((n, n))
        self._extra_rate[hot] = np.exp(rng.uniform(lo, hi, int(hot.sum())))
        response = np.ones((n, n))
        if c.prnu_rms > 0:
            response = np.clip(1.0 + rng.normal(0.0, c.prnu_rms, (n, n)), 0.0, None)
        response[self._dead] = c.dead_response
        self._response = response
        for a in (self._hot, self._dead, self._bad, self._extra_rate, self._response):
            a.setflags(write=False)
        span = c.saturation_dn - c.linear_limit_dn
        k = c.nonlinearity_at_saturation * c.saturation_dn / span**2
        # true per-coadd level (DN) at which the bent response reaches saturation_dn
        self._nl_k = k
        if k > 0:
            self._x_clip = c.linear_limit_dn + (1.0 - math.sqrt(1.0 - 4.0 * k * span)) / (2.0 * k)
        else:
            self._x_clip = c.saturation_dn
        # per-coadd charge (e⁻) whose mean + 5σ reaches linear_limit_dn: above it, read exactly
        lim_e = c.linear_limit_dn * c.gain_e_per_dn
        self._lam_linear_e = ((-5.0 + math.sqrt(25.0 + 4.0 * lim_e)) / 2.0) ** 2

    # ---- maps ------------------------------------------------------------------------------

    @property
    def bad_pixel_map(self) -> np.ndarray:
        """Bad pixels (hot | dead), bool (full_frame_px, full_frame_px), fixed for the seed."""
        return self._bad

    @property
    def hot_pixel_map(self) -> np.ndarray:
        """Hot pixels (high dark current), bool, full frame."""
        return self._hot

    @property
    def dead_pixel_map(self) -> np.ndarray:
        """Dead pixels (response dead_response, read ≈ 0), bool, full frame."""
        return self._dead

    def bad_pixels(self, size: int, origin_px: tuple[int, int] | None = None) -> np.ndarray:
        """The bad-pixel map cut to a sub-array."""
        x0, y0 = self._origin(size, origin_px)
        return self._bad[y0:y0 + size, x0:x0 + size]

    # ---- validation ------------------------------------------------------------------------

    def min_itime_s(self, subarray: int) -> float:
        """Minimum integration time per coadd (s) for a sub-array size."""
        lim = self.config.limits
        if subarray not in lim.subarrays_px:
            raise ValueError(f"sub-array must be one of {list(lim.subarrays_px)} px "
                             f"(got {subarray})")
        return lim.min_itime_s[subarray]

    def read_pairs(self, sampmode: int, reads: int | None = None) -> int:
        """Number of read pairs for a sampling mode (CDS: 1; MCDS/UTR: reads or mcds_reads)."""
        modes = self.config.limits.sampmodes
        if sampmode not in modes:
            raise ValueError(f"sampmode must be one of {list(modes)} (2 = CDS, 3 = MCDS, "
                             f"4 = UTR) (got {sampmode})")
        if sampmode == 2:
            return 1
        n = self.config.mcds_reads if reads is None else int(reads)
        if n < 1:
            raise ValueError(f"reads must be >= 1 (got {reads})")
        return n

    def read_noise_e(self, sampmode: int = 2, reads: int | None = None) -> float:
        """Effective read noise per coadd (e-) for a sampling mode."""
        return self.config.read_noise_e / math.sqrt(self.read_pairs(sampmode, reads))

    def validate(self, itime_s: float, coadds: int, subarray: int, sampmode: int = 2,
                 origin_px: tuple[int, int] | None = None) -> None:
        """Raise ValueError with a clear message if NIRC2 could not take these settings."""
        tmin = self.min_itime_s(subarray)
        if not itime_s >= tmin:
            raise ValueError(f"itime {itime_s} s is below the minimum {tmin} s for a "
                             f"{subarray} px sub-array")
        if int(coadds) != coadds or coadds < 1:
            raise ValueError(f"coadds must be an integer >= 1 (got {coadds})")
        self.read_pairs(sampmode)
        self._origin(subarray, origin_px)

    def _origin(self, size: int, origin_px: tuple[int, int] | None) -> tuple[int, int]:
        n = self.config.full_frame_px
        if origin_px is None:
            return subarray_origin(size, n)
        x0, y0 = int(origin_px[0]), int(origin_px[1])
        if not (0 <= x0 <= n - size and 0 <= y0 <= n - size):
            raise ValueError(f"sub-array of {size} px at origin {origin_px} falls outside the "
                             f"{n} px detector")
        return x0, y0

    # ---- sky -------------------------------------------------------------------------------

    def sky_rate(self, shape: int | tuple[int, int], origin: tuple[int, int] | None = None,
                 vortex_center_full_px: tuple[float, float] | None = None,
                 glow: bool = True, *, level: float = 1.0,
                 gradient: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Sky background rate (e-/s/px) on a sub-array, with the vortex-centre glow if asked.

        level scales the whole thermal background (sky and glow, which is ≈ 3 % of it);
        gradient (gx, gy) raises it by gx·level (gy·level) from the detector's centre to its
        +x (+y) edge. Separable: one output array, no cached maps.
        """
        h, w = (shape, shape) if isinstance(shape, int) else shape
        c = self.config
        n = c.full_frame_px
        x0, y0 = ((n - w) // 2, (n - h) // 2) if origin is None else origin
        sky = c.sky_e_per_s_px * float(level)
        half = n / 2.0
        gx, gy = (float(v) for v in gradient)
        row = sky * (1.0 + gx * (np.arange(w) + x0 - (n - 1) / 2.0) / half)
        col = sky * gy * (np.arange(h) + y0 - (n - 1) / 2.0) / half
        rate = row[None, :] + col[:, None]
        if glow and c.glow_contrast > 0:
            cx, cy = vortex_center_full_px or c.glow_center_full_px
            ex = np.exp(-0.5 * ((np.arange(w) + x0 - cx) / c.glow_sigma_px) ** 2)
            ey = np.exp(-0.5 * ((np.arange(h) + y0 - cy) / c.glow_sigma_px) ** 2)
            rate += np.outer(ey * (sky * c.glow_contrast), ex)
        return rate

    # ---- reading ---------------------------------------------------------------------------

    def response(self, x_dn: np.ndarray) -> np.ndarray:
        """Bent, clipped per-coadd reading (DN) of a true per-coadd level x_dn (noise-free)."""
        c = self.config
        x = np.asarray(x_dn, dtype=float)
        excess = np.clip(x - c.linear_limit_dn, 0.0, None)
        y = np.where(x < self._x_clip, x - self._nl_k * excess**2, c.saturation_dn)
        return np.minimum(y, c.saturation_dn)

    def read(self, expected_e_per_s: np.ndarray, itime_s: float, coadds: int, sampmode: int = 2,
             rng: np.random.Generator | None = None, *,
             origin_px: tuple[int, int] | None = None, reads: int | None = None,
             check_itime: bool = True) -> np.ndarray:
        """One NIRC2 frame (DN, float32, summed over coadds) from an expected e-/s/px rate.

        expected_e_per_s is the star + halo + sky + glow rate on the sub-array (the caller
        builds the sum); dark current and the bad pixels of this sub-array are added here.
        origin_px is the sub-array's full-frame (x0, y0), centred by default.
        """
        rate_in = np.asarray(expected_e_per_s, dtype=float)
        if rate_in.ndim != 2 or rate_in.shape[0] != rate_in.shape[1]:
            raise ValueError(f"expected a square sub-array rate, got shape {rate_in.shape}")
        size = rate_in.shape[0]
        if check_itime:
            self.validate(itime_s, coadds, size, sampmode, origin_px)
        elif size not in self.config.limits.subarrays_px:
            raise ValueError(f"sub-array must be one of {list(self.config.limits.subarrays_px)} "
                             f"px (got {size})")
        if np.any(rate_in < 0) or not np.all(np.isfinite(rate_in)):
            raise ValueError("expected_e_per_s must be finite and >= 0")
        rng = rng if rng is not None else np.random.default_rng()
        c = self.config
        x0, y0 = self._origin(size, origin_px)
        sl = (slice(y0, y0 + size), slice(x0, x0 + size))
        n = int(coadds)
        g = c.gain_e_per_dn
        rn_dn = self.read_noise_e(sampmode, reads) / g

        # Per-coadd mean charge (e⁻), in place: a 1024² frame holds one float64 and two
        # float32 arrays at a time, however long the exposure or many the coadds.
        lam = rate_in * self._response[sl]
        lam += self._extra_rate[sl]
        lam += c.dark_e_per_s
        lam *= itime_s
        z = rng.standard_normal(lam.shape, dtype=np.float32)
        # Nearly every pixel is linear in every coadd and collects ≥ _NORMAL_MIN_E over the
        # frame: its sum of N coadds of Poisson charge and read noise is then one normal of
        # the summed mean and variance (one draw, float32).  The others are read exactly.
        out = np.multiply(lam, n / g, out=np.empty(lam.shape, dtype=np.float32),
                          casting="same_kind")
        sd = np.multiply(out, np.float32(1.0 / g))          # photon variance, DN²
        sd += np.float32(n * rn_dn * rn_dn)
        np.sqrt(sd, out=sd)
        sd *= z
        out += sd
        del sd
        exact = (lam < _NORMAL_MIN_E / n) | (lam > self._lam_linear_e)
        if np.any(exact):
            idx = np.flatnonzero(exact)
            del exact
            lam_x = lam.reshape(-1)[idx]
            del lam
            hi, lo = self._bounds_dn(lam_x)
            # near saturation some coadds clip, others not: coadd by coadd unless that makes
            # more than _MAX_PER_COADD_DRAWS draws in the frame (then their normal limit)
            per_coadd = n * int(np.count_nonzero((hi > self._x_clip) & (lo <= self._x_clip))) \
                <= _MAX_PER_COADD_DRAWS
            del hi, lo
            flat, zf = out.reshape(-1), z.reshape(-1)
            for i in range(0, idx.size, _EXACT_CHUNK):   # bounded memory, however many
                part = idx[i:i + _EXACT_CHUNK]
                flat[part] = self._read_exact(lam_x[i:i + _EXACT_CHUNK], n, zf[part], rn_dn,
                                              rng, per_coadd=per_coadd)
        return out

    def _bounds_dn(self, lam_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-coadd mean ± 5σ (DN) of a per-coadd mean charge lam_e (e⁻)."""
        g = self.config.gain_e_per_dn
        spread = 5.0 * np.sqrt(lam_e)
        return (lam_e + spread) / g, np.subtract(lam_e, spread, out=spread) / g

    def _read_exact(self, lam_e: np.ndarray, n: int, z: np.ndarray, rn_dn: float,
                    rng: np.random.Generator, *, per_coadd: bool = True) -> np.ndarray:
        """Sum over n coadds (DN) of pixels of per-coadd mean charge lam_e, read exactly.

        Per coadd the charge is Poisson(lam_e), bent by the non-linearity and clipped at
        saturation; read noise rn_dn per coadd (z: their standard normals).  Pixels linear in
        every coadd: one Poisson draw of the summed mean.  Between x_lin and saturation the
        non-linearity is applied to the coadd-mean level of that draw (error of order
        δ·var/(sat·x), negligible).  Pixels that may clip in some coadds: coadd by coadd if
        per_coadd, else their normal limit (_sum_of_clipped_coadds); saturated in every
        coadd: n·saturation_dn.
        """
        c = self.config
        g = c.gain_e_per_dn
        hi, lo = self._bounds_dn(lam_e)
        out = rng.poisson(lam_e * n).astype(np.float64)
        out /= g
        bent = hi > c.linear_limit_dn
        if np.any(bent):
            out[bent] = n * self.response(out[bent] / n)
        edge = np.flatnonzero((hi > self._x_clip) & (lo <= self._x_clip))
        if edge.size:
            lam_edge = lam_e[edge]
            if per_coadd:
                # draw them one by one (in chunks of ≈ 4 M draws, so that a frame full of
                # such pixels stays in memory)
                chunk = max(1, 4_000_000 // n)
                for i in range(0, edge.size, chunk):
                    lam = lam_edge[i:i + chunk]
                    per = rng.poisson(np.broadcast_to(lam, (n, lam.size)))
                    out[edge[i:i + chunk]] = self.response(per / g).sum(axis=0)
            else:
                out[edge] = self._sum_of_clipped_coadds(lam_edge, n, rng)
        out[lo > self._x_clip] = n * c.saturation_dn
        if rn_dn > 0:
            out += (rn_dn * math.sqrt(n)) * z
        return out

    def _sum_of_clipped_coadds(self, lam_e: np.ndarray, n: int,
                               rng: np.random.Generator) -> np.ndarray:
        """Sum over n coadds of response(Poisson(λ)/g), drawn from its normal limit.

        Used when drawing every coadd would cost more than _MAX_PER_COADD_DRAWS (a long
        exposure with many coadds near saturation): the sum of n iid readings has mean n·E[f]
        and variance n·Var[f] (central limit, n large); E[f] and E[f²] are taken over the
        Poisson charge in its normal approximation (λ ≫ 1 near saturation) by Gauss–Hermite
        quadrature. Cost and memory are O(pixels), whatever n.
        """
        g = self.config.gain_e_per_dn
        nodes, weights = np.polynomial.hermite_e.hermegauss(24)
        weights = weights / weights.sum()
        mean = np.empty(lam_e.shape)
        var = np.empty(lam_e.shape)
        chunk = 65536   # 24 nodes × 64 k pixels: ≈ 12 MB of work arrays at a time
        for i in range(0, lam_e.size, chunk):
            lam = lam_e[i:i + chunk]
            x = lam[:, None] / g + (np.sqrt(lam) / g)[:, None] * nodes[None, :]
            f = self.response(np.clip(x, 0.0, None))
            m = f @ weights
            mean[i:i + chunk] = m
            var[i:i + chunk] = np.clip((f * f) @ weights - m * m, 0.0, None)
        return n * mean + np.sqrt(n * var) * rng.standard_normal(mean.shape)

    def expected_dn(self, expected_e_per_s: np.ndarray, itime_s: float, coadds: int, *,
                    origin_px: tuple[int, int] | None = None) -> np.ndarray:
        """Noise-free frame (DN, summed over coadds) for the same inputs as read()."""
        rate_in = np.asarray(expected_e_per_s, dtype=float)
        size = rate_in.shape[0]
        x0, y0 = self._origin(size, origin_px)
        sl = (slice(y0, y0 + size), slice(x0, x0 + size))
        rate = rate_in * self._response[sl] + self._extra_rate[sl] + self.config.dark_e_per_s
        return coadds * self.response(rate * itime_s / self.config.gain_e_per_dn)
