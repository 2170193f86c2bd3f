"""Keck/NIRC2 vortex-coronagraph train (HCIPy): pupil, vortex, Lyot stop → detector images."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, get_args

import hcipy as hp
import numpy as np
from scipy import fft as sp_fft
from scipy.optimize import brentq

from qacitsd.core.plate import Plate
from qacitsd.runtime.logs import get_logger

VortexKind = Literal["scalar+2", "scalar-2", "vector"]


# Zernike names → Noll index (hcipy's noll_to_zernike: m > 0 is the cos term, m < 0 the sin term).
ZERNIKE_NOLL: dict[str, int] = {
    "defocus": 4,
    "astig45": 5,
    "astig0": 6,
    "coma_y": 7,
    "coma_x": 8,
    "trefoil30": 9,
    "trefoil0": 10,
    "spherical": 11,
}

# Keck segments are 1.8 m corner to corner; only their pitch/size ratio to the circumscribed
# diameter matters once the pupil is scaled to 10.93 m (below).
_SPIDER_ANGLES_DEG = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
_NUM_RINGS = 3


@dataclass(frozen=True)
class OpticsSampling:
    """Numerical sampling of the optical train (pupil pixels, vortex multi-scale MFT, patch)."""

    pupil_px: int = 256
    pupil_supersample: int = 8
    vortex_q: int = 8
    vortex_scaling_factor: int = 4
    vortex_window_size: int = 32
    patch_px: int = 128
    single_precision: bool = False  # complex64 propagation: ≈ 2× faster, ΔI agrees to ~1e-6


# Named sampling profiles, measured by `qacits-sim characterize` (docs/simulator-vs-paper.md):
# "default" sits within 2 % of "converged" on the QACITS slopes (outer a +1.6 %, inner c
# +0.6 %), "precise" within 0.1 %, "fast" (tests) within 4 %.  Pupil pixels and their
# supersampling dominate; vortex_q beyond 4 changes nothing at charge 2.
SAMPLING_PROFILES: dict[str, OpticsSampling] = {
    "fast": OpticsSampling(pupil_px=128, pupil_supersample=4, vortex_q=8,
                           vortex_scaling_factor=4, vortex_window_size=16, patch_px=96,
                           single_precision=True),
    "default": OpticsSampling(),
    "precise": OpticsSampling(pupil_px=384),
    "converged": OpticsSampling(pupil_px=512, pupil_supersample=8, vortex_q=1024,
                                vortex_scaling_factor=4, vortex_window_size=32, patch_px=128),
}


@dataclass(frozen=True)
class OpticsConfig:
    """Physical configuration of the Keck/NIRC2 L′ vortex train (Table 1 of the paper)."""

    wavelength_m: float = 3.776e-6
    pixel_scale_mas: float = 9.971
    pupil_diameter_m: float = 10.93
    lyot_outer_fraction: float = 0.80
    lyot_inner_fraction: float = 0.27
    lyot_spider_fraction: float = 0.0061
    obstruction_fraction: float = 0.24
    spider_fraction: float = 0.0023
    gap_fraction: float = 2.7e-4
    vortex: VortexKind = "scalar+2"
    sampling: OpticsSampling = field(default_factory=OpticsSampling)

    @property
    def plate(self) -> Plate:
        """λ, D_L (the Lyot stop's outer diameter) and the pixel scale of this train."""
        return Plate.from_pupil(self.wavelength_m, self.pupil_diameter_m,
                                self.lyot_outer_fraction, self.pixel_scale_mas)


def keck_segment_flat_m(pupil_diameter_m: float, gap_m: float) -> float:
    """Segment flat-to-flat size for which 3 rings of hexagons (pitch flat + gap) span the pupil."""
    centres = hp.make_hexagonal_grid(1.0, _NUM_RINGS)
    cx = np.asarray(centres.x)
    cy = np.asarray(centres.y)
    # hcipy's grid has neighbours at 30° + k·60°, so the flats face them and corners sit at k·60°.
    ang = np.deg2rad(np.arange(6) * 60.0)

    def excess(flat: float) -> float:
        pitch = flat + gap_m
        r = flat / math.sqrt(3.0)
        px = cx[:, None] * pitch + r * np.cos(ang)[None, :]
        py = cy[:, None] * pitch + r * np.sin(ang)[None, :]
        return float(2.0 * np.hypot(px, py).max() - pupil_diameter_m)

    return float(brentq(excess, 0.01 * pupil_diameter_m, 0.5 * pupil_diameter_m, xtol=1e-12))


def keck_segment_centres(config: OpticsConfig) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(x_m, y_m, flat_m, pitch_m) of the 36 Keck segments (the central one is absent)."""
    d = config.pupil_diameter_m
    flat = keck_segment_flat_m(d, config.gap_fraction * d)
    pitch = flat + config.gap_fraction * d
    centres = hp.make_hexagonal_grid(pitch, _NUM_RINGS)
    keep = np.hypot(centres.x, centres.y) > 0.5 * pitch
    return np.asarray(centres.x)[keep], np.asarray(centres.y)[keep], flat, pitch


def make_keck_pupil(config: OpticsConfig, *, gaps: bool = True, spiders: bool = True,
                    obstruction: bool = True) -> hp.field.field_generator:
    """Keck entrance pupil to Table 1: 36 hexagons, gaps, central obstruction, three spiders."""
    d = config.pupil_diameter_m
    gap_m = config.gap_fraction * d if gaps else 0.0
    cx, cy, _, pitch = keck_segment_centres(config)
    segment = hp.make_hexagonal_aperture(2.0 / math.sqrt(3.0) * (pitch - gap_m), np.pi / 2)
    positions = hp.CartesianGrid(hp.UnstructuredCoords([cx, cy]))
    segmented = hp.make_segmented_aperture(segment, positions)
    obstruction_gen = hp.make_circular_aperture(config.obstruction_fraction * d)
    spider_gens = [hp.make_spider_infinite([0, 0], a, config.spider_fraction * d)
                   for a in _SPIDER_ANGLES_DEG]

    def func(grid: hp.Grid) -> hp.Field:
        if grid.is_regular:
            res = np.asarray(segmented(grid), dtype=float)
        else:
            # hcipy's masked segment union only writes through on regular grids.
            res = np.zeros(grid.size)
            for p in positions.points:
                res = np.maximum(res, np.asarray(segment(grid.shifted(-p)), dtype=float))
        if obstruction:
            res = res * (1 - obstruction_gen(grid))
        if spiders:
            for s in spider_gens:
                res = res * s(grid)
        return hp.Field(res, grid)

    return func


def make_lyot_stop(config: OpticsConfig, shift: tuple[float, float] = (0.0, 0.0),
                   rotation_deg: float = 0.0) -> hp.field.field_generator:
    """NIRC2 Lyot stop to Table 1, rotated about its centre then shifted (fraction of D)."""
    d = config.pupil_diameter_m
    outer = hp.make_circular_aperture(config.lyot_outer_fraction * d)
    inner = hp.make_circular_aperture(config.lyot_inner_fraction * d)
    spider_gens = [hp.make_spider_infinite([0, 0], a, config.lyot_spider_fraction * d)
                   for a in _SPIDER_ANGLES_DEG]

    def stop(grid: hp.Grid) -> hp.Field:
        res = np.asarray(outer(grid), dtype=float) * (1 - inner(grid))
        for s in spider_gens:
            res = res * s(grid)
        return hp.Field(res, grid)

    rotated = hp.make_rotated_aperture(stop, np.deg2rad(rotation_deg)) if rotation_deg else stop
    if shift[0] or shift[1]:
        return hp.make_shifted_aperture(rotated, np.array([shift[0] * d, shift[1] * d]))
    return rotated


def _mft_matrix(coords_m: np.ndarray, n_out: int, center_px: float, pixel_rad: float,
                wavelength_m: float) -> np.ndarray:
    """(n_out, n_in) matrix exp(−2πi x θ/λ) onto pixels whose optical axis is at center_px."""
    theta = (np.arange(n_out) - center_px) * pixel_rad
    step = np.diff(coords_m)
    if coords_m.size < 2 or not np.allclose(step, step[0], rtol=1e-9, atol=0.0):
        return np.exp(-2j * np.pi * np.outer(theta, coords_m) / wavelength_m)
    # On a uniform grid row j is a geometric series a_j·r_j^l: 2·n_out complex exponentials and
    # a running product instead of n_out·n_in exponentials (5× faster; within 1e-12 of them,
    # so the complex64 matrices agree but for one ulp in ≈ 1 element in 20 000).
    u = (-2.0 * np.pi / wavelength_m) * theta
    out = np.empty((n_out, coords_m.size), dtype=np.complex128)
    out[:, 0] = np.exp(1j * u * coords_m[0])
    out[:, 1:] = np.exp(1j * u * step[0])[:, None]
    return np.cumprod(out, axis=1, out=out)


_ROW_PAD = 16   # elements added to the rows of arrays transformed along their columns


class _BatchedVortex:
    """HCIPy's multi-scale vortex (its precomputed focal masks), run batched with numpy.

    Level 0 is an FFT filter on the 2× padded pupil, the finer levels are MFTs onto small focal
    windows (HCIPy's MultiScaleCoronagraph).  Here every level runs on a whole (m, N, N) stack
    with matrix products, the forward transforms are shared by both handednesses, and the
    backward transforms produce only the Lyot stop's bounding box.
    """

    def __init__(self, vortices: list[hp.VortexCoronagraph], pupil_grid: hp.Grid,
                 dtype: type = np.complex128):
        self.dtype = dtype
        self._buffers_key: tuple[int, int] | None = None
        self._buffers: tuple[np.ndarray, ...] = ()
        p0 = vortices[0].props[0]
        self.cut = tuple(p0.cutout)
        self.pad_shape = tuple(int(v) for v in p0.internal_grid.shape)
        self.tf0: list[np.ndarray] = [
            np.fft.ifftshift(np.asarray(vc.focal_masks[0]).reshape(self.pad_shape)).astype(dtype)
            for vc in vortices
        ]
        x, y = (np.asarray(c, dtype=float) for c in pupil_grid.separated_coords)
        w_in = float(np.mean(pupil_grid.weights))
        self.levels: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                list[np.ndarray]]] = []
        for i in range(1, len(vortices[0].props)):
            fg = vortices[0].props[i]._output_grid
            fx, fy = (np.asarray(c, dtype=float) for c in fg.separated_coords)
            w_out = float(np.mean(fg.weights))
            m1 = np.exp(-2j * np.pi * np.outer(fy, y))          # (My, Ny)
            m2 = np.exp(-2j * np.pi * np.outer(x, fx))          # (Nx, Mx)
            masks = [np.asarray(vc.focal_masks[i]).reshape(fy.size, fx.size) * w_in * w_out
                     for vc in vortices]
            self.levels.append((m1.astype(dtype), m2.astype(dtype),
                                np.conj(m1).T.astype(dtype), np.conj(m2).T.astype(dtype),
                                [mk.astype(dtype) for mk in masks]))

    def _work(self, m: int, n_rows: int) -> tuple[np.ndarray, ...]:
        """Work arrays of a batch of m, kept between calls (a fresh 8-40 MB array is
        page-faulted in anew each time).  The two transformed along y have their rows padded
        by _ROW_PAD elements: a 4 KiB row stride maps a column's elements onto a few cache sets
        and made those transforms ≈ 2× slower (measured); the numbers are the same."""
        # Sized for the largest batch yet: a smaller one (a frame's last) uses their first m.
        key = self._buffers_key
        if key is None or key[1] != n_rows or key[0] < m:
            ny, nx = self.pad_shape
            self._buffers = (np.zeros((m, n_rows, nx), dtype=self.dtype),
                             np.zeros((m, ny, nx + _ROW_PAD), dtype=self.dtype)[..., :nx],
                             np.empty((m, ny, nx + _ROW_PAD), dtype=self.dtype)[..., :nx])
            self._buffers_key = (m, n_rows)
        return tuple(b[:m] for b in self._buffers)

    def forward(self, pupil: np.ndarray, rows: slice, cols: slice) -> list[np.ndarray]:
        """Lyot-plane fields (m, rows, cols) behind each handedness, before the Lyot stop."""
        e: np.ndarray = pupil.astype(self.dtype, copy=False)
        m = e.shape[0]
        cut_y, cut_x = self.cut
        half, padded, work = self._work(m, e.shape[1])
        # Pruned 2-D FFT of the zero-padded pupil: the rows outside the pupil are zero, so
        # transform along x on the pupil rows only, then along y.  The transforms run in place
        # in the kept arrays, so their zero margins are laid again each call.
        half[:, :, :cut_x.start] = 0
        half[:, :, cut_x.stop:] = 0
        half[:, :, cut_x] = e
        half = sp_fft.fft(half, axis=-1, overwrite_x=True)
        padded[:, :cut_y.start] = 0
        padded[:, cut_y.stop:] = 0
        padded[:, cut_y, :] = half
        spec = sp_fft.fft(padded, axis=-2, overwrite_x=True)
        r0, r1, _ = rows.indices(e.shape[1])
        c0, c1, _ = cols.indices(e.shape[2])
        keep_rows = slice(cut_y.start + r0, cut_y.start + r1)
        keep_cols = slice(cut_x.start + c0, cut_x.start + c1)
        out = []
        for tf in self.tf0:
            # Inverse: along y for every column, then along x only on the rows we keep.
            np.multiply(spec, tf, out=work)
            back = sp_fft.ifft(work, axis=-2, overwrite_x=True)[:, keep_rows, :]
            back = sp_fft.ifft(back, axis=-1, overwrite_x=True)
            out.append(np.array(back[:, :, keep_cols]))
        for m1, m2, m1h, m2h, masks in self.levels:
            focal = m1[None] @ e @ m2[None]
            left = m1h[rows]
            right = m2h[:, cols]
            for k, mask in enumerate(masks):
                out[k] += left[None] @ (focal * mask[None]) @ right[None]
        return out


class KeckVortexOptics:
    """The optical train: entrance pupil → charge-2 vortex → Lyot stop → detector pixels."""

    def __init__(self, config: OpticsConfig | None = None, *, batch: int = 8):
        cfg = config or OpticsConfig()
        if cfg.vortex not in get_args(VortexKind):
            raise ValueError(f"vortex must be one of {get_args(VortexKind)}, got {cfg.vortex!r}")
        self.config = cfg
        self.plate = cfg.plate
        self.batch = max(1, int(batch))
        s = cfg.sampling
        self._log = get_logger("sim.optics", pupil_px=s.pupil_px, vortex=cfg.vortex)
        d = cfg.pupil_diameter_m
        self.pupil_grid = hp.make_pupil_grid(s.pupil_px, d)
        self.aperture = hp.evaluate_supersampled(make_keck_pupil(cfg), self.pupil_grid,
                                                 s.pupil_supersample)
        self._coords_m = np.asarray(self.pupil_grid.separated_coords[0], dtype=float)
        self._dx_m = d / s.pupil_px
        shaped = (s.pupil_px, s.pupil_px)
        xs = np.asarray(self.pupil_grid.x, dtype=float).reshape(shaped)
        ys = np.asarray(self.pupil_grid.y, dtype=float).reshape(shaped)
        # Tilt basis: phase (rad) per λ/D_L of tip-tilt, precomputed.
        self._tilt_x = 2 * np.pi * xs / self.lyot_diameter_m
        self._tilt_y = 2 * np.pi * ys / self.lyot_diameter_m
        self._aperture_2d = np.asarray(self.aperture, dtype=float).reshape(shaped)
        self._aperture_f32 = self._aperture_2d.astype(np.float32)
        charges = {"scalar+2": (2,), "scalar-2": (-2,), "vector": (2, -2)}[cfg.vortex]
        self._vortices = [
            hp.VortexCoronagraph(self.pupil_grid, c, q=s.vortex_q,
                                 scaling_factor=s.vortex_scaling_factor,
                                 window_size=s.vortex_window_size)
            for c in charges
        ]
        self._batched = _BatchedVortex(self._vortices, self.pupil_grid,
                                       np.complex64 if s.single_precision else np.complex128)
        self._static_phase = np.zeros(shaped)
        self.aberrations_nm: dict[str, float] = {}
        self._zernike_cache: dict[int, np.ndarray] = {}
        self._mft_cache: dict[tuple[int, float, float, float],
                              tuple[np.ndarray, np.ndarray]] = {}
        self.set_lyot()

    # ------------------------------------------------------------------ geometry
    @property
    def lyot_diameter_m(self) -> float:
        """D_L: the Lyot stop's outer diameter in metres at the entrance-pupil scale."""
        return self.plate.lyot_diameter_m

    @property
    def lod_rad(self) -> float:
        """λ/D_L in radians."""
        return self.plate.lod_rad

    @property
    def lod_mas(self) -> float:
        """λ/D_L in milliarcseconds."""
        return self.plate.lod_mas

    @property
    def lod_px(self) -> float:
        """λ/D_L in detector pixels."""
        return self.plate.lod_px

    @property
    def lyot_shift(self) -> tuple[float, float]:
        """Current Lyot-stop shift (fraction of the pupil diameter)."""
        return self._lyot_shift

    @property
    def lyot_rotation_deg(self) -> float:
        """Current Lyot-stop rotation (degrees)."""
        return self._lyot_rotation_deg

    @property
    def lyot_stop(self) -> hp.Field:
        """The Lyot stop transmission on the pupil grid."""
        return self._lyot_field

    def set_lyot(self, shift: tuple[float, float] = (0.0, 0.0), rotation_deg: float = 0.0) -> None:
        """Place the Lyot stop: shift (fraction of the 10.93 m diameter) and rotation (degrees)."""
        s = self.config.sampling
        shift = (float(shift[0]), float(shift[1]))
        gen = make_lyot_stop(self.config, shift, float(rotation_deg))
        self._lyot_field = hp.evaluate_supersampled(gen, self.pupil_grid, s.pupil_supersample)
        self._lyot_shift = shift
        self._lyot_rotation_deg = float(rotation_deg)
        lyot = np.asarray(self._lyot_field, dtype=float).reshape(s.pupil_px, s.pupil_px)
        rows = np.flatnonzero(lyot.any(axis=1))
        cols = np.flatnonzero(lyot.any(axis=0))
        # Only the Lyot stop's bounding box feeds the detector MFT: crop to it.
        self._rows = slice(int(rows[0]), int(rows[-1]) + 1)
        self._cols = slice(int(cols[0]), int(cols[-1]) + 1)
        self._lyot_crop = lyot[self._rows, self._cols]
        crop32 = self._lyot_crop.astype(np.float32)
        # float32 only when it holds the stop exactly (then the products are the same numbers)
        self._lyot_crop_f32 = crop32 if np.array_equal(crop32, self._lyot_crop) else \
            self._lyot_crop
        off_axis = self._aperture_2d * lyot
        # Total off-axis PSF power through the Lyot stop: the image unit.
        self._power_ref = float(np.sum(off_axis**2) * self._dx_m**2)
        self._mft_cache.clear()

    def _zernike(self, j: int) -> np.ndarray:
        """Noll-normalised Zernike j on the 10.93 m disk, (N, N), cached (HCIPy evaluates it)."""
        z = self._zernike_cache.get(j)
        if z is None:
            n_pix = self.config.sampling.pupil_px
            n, m = hp.noll_to_zernike(j)
            z = np.asarray(hp.zernike(n, m, self.config.pupil_diameter_m, self.pupil_grid),
                           dtype=float).reshape(n_pix, n_pix)
            z.setflags(write=False)
            self._zernike_cache[j] = z
        return z

    def set_aberrations(self, zernike_nm: dict[str, float]) -> None:
        """Static aberrations: Noll-normalised Zernike coefficients (nm rms) on the 10.93 m disk.

        Keys are names (ZERNIKE_NOLL) or "nollJ"; two keys for the same mode add up (a named
        defocus and the NCPA's noll4). Phases are in radians at the reference wavelength.
        """
        s = self.config.sampling
        by_noll: dict[int, float] = {}
        for name, nm in zernike_nm.items():
            if name in ZERNIKE_NOLL:
                j = ZERNIKE_NOLL[name]
            elif name.startswith("noll") and name[4:].isdigit() and int(name[4:]) >= 1:
                j = int(name[4:])
            else:
                raise ValueError(
                    f"unknown aberration {name!r}; use {sorted(ZERNIKE_NOLL)} or nollJ")
            by_noll[j] = by_noll.get(j, 0.0) + float(nm)
        phase = np.zeros((s.pupil_px, s.pupil_px))
        for j, nm in by_noll.items():
            if nm != 0.0:
                phase += (2 * np.pi * nm * 1e-9 / self.config.wavelength_m) * self._zernike(j)
        self._static_phase = phase
        self.aberrations_nm = dict(zernike_nm)

    # ------------------------------------------------------------------ propagation
    def _detector_mft(self, patch_px: int, center_px: tuple[float, float],
                      wavelength_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        lam = float(wavelength_m if wavelength_m is not None else self.config.wavelength_m)
        key = (patch_px, float(center_px[0]), float(center_px[1]), lam)
        cached = self._mft_cache.get(key)
        if cached is None:
            cached = self._detector_mft_uncached(patch_px, center_px, lam)
            if len(self._mft_cache) > 16:
                self._mft_cache.clear()
            self._mft_cache[key] = cached
        return cached

    def _mft_stack(self, patch_px: int, center_px: tuple[float, float],
                   wavelengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Detector MFT matrices for a batch: (P, R), (C, P) when one wavelength, else stacked."""
        lams = np.asarray(wavelengths_m, dtype=float)
        if np.all(lams == lams[0]):
            ay, axt = self._detector_mft(patch_px, center_px, float(lams[0]))
            return ay[None], axt[None]
        pairs = [self._detector_mft_uncached(patch_px, center_px, float(lam)) for lam in lams]
        return np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])

    def _detector_mft_uncached(self, patch_px: int, center_px: tuple[float, float],
                               wavelength_m: float) -> tuple[np.ndarray, np.ndarray]:
        # Stratified band sampling gives every realisation its own wavelength: caching those
        # would only evict the reference wavelength's matrices.
        pix_rad = self.plate.pixel_rad
        ax = _mft_matrix(self._coords_m[self._cols], patch_px, center_px[0], pix_rad,
                         wavelength_m)
        ay = _mft_matrix(self._coords_m[self._rows], patch_px, center_px[1], pix_rad,
                         wavelength_m)
        dtype = np.complex64 if self.config.sampling.single_precision else np.complex128
        return ay.astype(dtype), np.ascontiguousarray(ax.T).astype(dtype)

    def _intensity_scale(self, wavelength_m: float | np.ndarray | None = None
                         ) -> float | np.ndarray:
        """Detector |MFT|² → fraction of the off-axis PSF power per pixel, at a wavelength.

        ∝ 1/λ²: the same power spread over a PSF (λ/λ₀)² times larger in pixels.
        """
        pix_rad = self.plate.pixel_rad
        lam = self.config.wavelength_m if wavelength_m is None else wavelength_m
        return self._dx_m**4 * pix_rad**2 / np.square(lam) / self._power_ref

    def phase_scale(self, wavelengths_m: np.ndarray | None, m: int) -> np.ndarray:
        """(m,) λ₀/λ: a path difference's phase at λ over its phase at the reference λ₀."""
        if wavelengths_m is None:
            return np.ones(m)
        lams = np.asarray(wavelengths_m, dtype=float).reshape(-1)
        if lams.size != m or not np.all(lams > 0):
            raise ValueError(f"wavelengths_m must hold {m} positive values")
        return self.config.wavelength_m / lams

    def _phase(self, tt_lod: np.ndarray, phase_screens: np.ndarray | None,
               scale: np.ndarray | None = None) -> np.ndarray:
        """(m, N, N) pupil phase (rad): static + tilt (+ screens), all at λ₀ then × λ₀/λ.

        Tip-tilt is an angle in units of λ₀/D_L and aberrations and screens are path
        differences expressed at λ₀: at another wavelength every term scales by λ₀/λ.
        """
        phase = (self._static_phase[None]
                 + tt_lod[:, 0, None, None] * self._tilt_x[None]
                 + tt_lod[:, 1, None, None] * self._tilt_y[None])
        if phase_screens is not None:
            phase = phase + phase_screens
        if scale is not None and np.any(scale != 1.0):
            phase = phase * scale[:, None, None]
        return phase

    def _complex_exp(self, phase: np.ndarray) -> np.ndarray:
        single = self.config.sampling.single_precision
        if single:
            phase = phase.astype(np.float32)
        # cos + i·sin into a preallocated array is several times faster than complex exp.
        field = np.empty(phase.shape, dtype=np.complex64 if single else np.complex128)
        field.real = np.cos(phase)
        field.imag = np.sin(phase)
        return field

    def _pupil_fields(self, tt_lod: np.ndarray, phase_screens: np.ndarray | None,
                      scale: np.ndarray | None = None) -> np.ndarray:
        """(m, N, N) complex entrance-pupil fields for m tip-tilts (and screens, wavelengths)."""
        field = self._complex_exp(self._phase(tt_lod, phase_screens, scale))
        single = self.config.sampling.single_precision
        field *= (self._aperture_f32 if single else self._aperture_2d)[None]
        return field

    def _to_detector(self, pupil: np.ndarray, coronagraph: bool, ay: np.ndarray,
                     axt: np.ndarray) -> list[np.ndarray]:
        """Detector fields (m, P, P), one array per vortex handedness, of m pupil fields."""
        if coronagraph:
            lyot_fields = self._batched.forward(pupil, self._rows, self._cols)
        else:
            lyot_fields = [pupil[:, self._rows, self._cols]]
        # The stop's transmissions are multiples of 1/64 (supersampled), exact in float32: the
        # product in the field's own precision is the one the float64 stop gave, cast back.
        crop = self._lyot_crop_f32 if lyot_fields[0].dtype == np.complex64 else self._lyot_crop
        out = []
        for lyot in lyot_fields:
            out.append(ay @ (lyot * crop[None]).astype(ay.dtype, copy=False) @ axt)
        return out

    def intensities(self, tt_lod: np.ndarray, *, center_px: tuple[float, float] | None = None,
                    phase_screens: np.ndarray | None = None, coronagraph: bool = True,
                    patch_px: int | None = None,
                    between_batches: Callable[[], None] | None = None,
                    wavelengths_m: np.ndarray | None = None) -> np.ndarray:
        """(m, P, P) images, one per row of tt_lod (m, 2) [and per screen]; units as image().

        wavelengths_m (m,), if given, propagates each row at its own wavelength (tip-tilt in
        λ₀/D_L, screens in rad at λ₀; the image unit stays the off-axis PSF power).
        between_batches, if given, is called before each propagation batch: it may raise to
        abandon the render (the World's cooperative cancel).
        """
        s = self.config.sampling
        n_pix = int(patch_px or s.patch_px)
        c = center_px if center_px is not None else ((n_pix - 1) / 2, (n_pix - 1) / 2)
        tts = np.atleast_2d(np.asarray(tt_lod, dtype=float))
        if phase_screens is not None:
            phase_screens = np.asarray(phase_screens, dtype=float)
            if phase_screens.ndim == 2:
                phase_screens = phase_screens[None]
            if phase_screens.shape[1:] != (s.pupil_px, s.pupil_px):
                raise ValueError(f"phase_screens must be (n, {s.pupil_px}, {s.pupil_px}), "
                                 f"got {phase_screens.shape}")
            if tts.shape[0] == 1:
                tts = np.repeat(tts, phase_screens.shape[0], axis=0)
            elif tts.shape[0] != phase_screens.shape[0]:
                raise ValueError("tt_lod rows must match the number of phase screens")
        center = (float(c[0]), float(c[1]))
        m = tts.shape[0]
        lams = (np.full(m, self.config.wavelength_m) if wavelengths_m is None
                else np.asarray(wavelengths_m, dtype=float).reshape(-1))
        scale_phase = self.phase_scale(lams, m)
        scale_int = np.broadcast_to(self._intensity_scale(lams), (m,))
        out = np.empty((m, n_pix, n_pix))
        for start in range(0, m, self.batch):
            if between_batches is not None:
                between_batches()
            stop = min(start + self.batch, m)
            screens = None if phase_screens is None else phase_screens[start:stop]
            pupil = self._pupil_fields(tts[start:stop], screens, scale_phase[start:stop])
            ay, axt = self._mft_stack(n_pix, center, lams[start:stop])
            fields = self._to_detector(pupil, coronagraph, ay, axt)
            acc = np.zeros((stop - start, n_pix, n_pix))
            for img in fields:
                acc += img.real**2 + img.imag**2
            out[start:stop] = acc * (scale_int[start:stop, None, None] / len(fields))
        return out

    def speckle_terms(self, tt_lod: np.ndarray, *, phase_screens: np.ndarray,
                      phase_variance_rad2: np.ndarray, center_px: tuple[float, float],
                      coronagraph: bool = True, patch_px: int | None = None,
                      wavelengths_m: np.ndarray | None = None,
                      between_batches: Callable[[], None] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mean coherent, cross and halo images of m AO realisations (units as image()).

        The pupil → detector map C is linear in the field, so with P the pupil field without
        AO residual, μ(x) = E[e^{iφ(x)}] = exp(−var(x)/2) (phase_variance_rad2 at λ₀, scaled
        by (λ₀/λ)²) and D = C[P·(e^{iφ} − μ)], each realisation's image splits exactly into
        |C[Pμ]|² (coherent, no AO noise), 2 Re(C[Pμ]* D) (cross: zero mean, the pinned
        speckle) and |D|² (the speckle halo). Returns the three means over the realisations
        (rows of tt_lod, screens and wavelengths); their sum is intensities()'s mean. Two
        propagations per realisation.
        """
        s = self.config.sampling
        n_pix = int(patch_px or s.patch_px)
        center = (float(center_px[0]), float(center_px[1]))
        tts = np.atleast_2d(np.asarray(tt_lod, dtype=float))
        screens = np.asarray(phase_screens, dtype=float)
        if screens.ndim == 2:
            screens = screens[None]
        m = screens.shape[0]
        if tts.shape[0] == 1:
            tts = np.repeat(tts, m, axis=0)
        if tts.shape[0] != m or screens.shape[1:] != (s.pupil_px, s.pupil_px):
            raise ValueError(f"need one tip-tilt per screen and screens of ({s.pupil_px}, "
                             f"{s.pupil_px}); got {tts.shape} and {screens.shape}")
        var = np.asarray(phase_variance_rad2, dtype=float)
        lams = (np.full(m, self.config.wavelength_m) if wavelengths_m is None
                else np.asarray(wavelengths_m, dtype=float).reshape(-1))
        scale_phase = self.phase_scale(lams, m)
        scale_int = np.broadcast_to(self._intensity_scale(lams), (m,))
        single = s.single_precision
        aperture = self._aperture_f32 if single else self._aperture_2d
        coherent = np.zeros((n_pix, n_pix))
        cross = np.zeros((n_pix, n_pix))
        halo = np.zeros((n_pix, n_pix))
        step = max(1, self.batch // 2)
        for start in range(0, m, step):
            if between_batches is not None:
                between_batches()
            stop = min(start + step, m)
            k = scale_phase[start:stop]
            base = self._complex_exp(self._phase(tts[start:stop], None, k)) * aperture[None]
            mu = np.exp(-0.5 * var[None] * (k * k)[:, None, None])
            resid = self._complex_exp(screens[start:stop] * k[:, None, None])
            b = stop - start
            if coronagraph:
                # The vortex takes the fields in its own precision: cast each product as it
                # is made (the same numbers as casting the float64 products afterwards).
                pupil = np.empty((2 * b, *base.shape[1:]), dtype=self._batched.dtype)
                np.multiply(base, mu, out=pupil[:b], casting="same_kind")
                np.multiply(base, resid - mu, out=pupil[b:], casting="same_kind")
            else:
                pupil = np.concatenate([base * mu, base * (resid - mu)])
            ay, axt = self._mft_stack(n_pix, center, lams[start:stop])
            if ay.shape[0] > 1:   # one pair per wavelength serves both halves of `pupil`
                ay, axt = np.concatenate([ay, ay]), np.concatenate([axt, axt])
            weight = scale_int[start:stop, None, None]
            fields = self._to_detector(pupil, coronagraph, ay, axt)
            for f in fields:
                e0, d = f[:b], f[b:]
                coherent += np.sum(weight * (e0.real**2 + e0.imag**2), axis=0)
                cross += np.sum(weight * 2.0 * (e0.real * d.real + e0.imag * d.imag), axis=0)
                halo += np.sum(weight * (d.real**2 + d.imag**2), axis=0)
            del fields, pupil
        norm = 1.0 / (m * (2 if self.config.vortex == "vector" else 1))
        return coherent * norm, cross * norm, halo * norm

    def lyot_fields_hcipy(self, pupil: np.ndarray) -> list[np.ndarray]:
        """Reference: Lyot-plane fields (m, N, N) from HCIPy's own (slower) forward()."""
        m, n, _ = pupil.shape
        fields = []
        wf = hp.Wavefront(hp.Field(pupil.reshape(m, n * n), self.pupil_grid), 1.0)
        for vc in self._vortices:
            lyot = vc.forward(wf)
            fields.append(np.asarray(lyot.electric_field).reshape(m, n, n))
        return fields

    def image(self, tt_lod: tuple[float, float], *, center_px: tuple[float, float] | None = None,
              phase_screens: np.ndarray | None = None, coronagraph: bool = True,
              patch_px: int | None = None) -> np.ndarray:
        """Mean detector image (fraction of the off-axis PSF power) with the star at tt_lod."""
        imgs = self.intensities(np.asarray([tt_lod], dtype=float), center_px=center_px,
                                phase_screens=phase_screens, coronagraph=coronagraph,
                                patch_px=patch_px)
        return imgs.mean(axis=0)

    def offaxis_psf(self, star_px: tuple[float, float], patch_px: int, *,
                    phase_screens: np.ndarray | None = None) -> np.ndarray:
        """Non-coronagraphic PSF (Lyot stop in, vortex out), star at star_px of the patch."""
        # Without the vortex only the star matters: put the optical axis on the star itself.
        return self.image((0.0, 0.0), center_px=star_px, phase_screens=phase_screens,
                          coronagraph=False, patch_px=patch_px)

    def with_sampling(self, sampling: OpticsSampling) -> KeckVortexOptics:
        """A new train with the same physics (Lyot placement, aberrations) and another sampling."""
        other = KeckVortexOptics(replace(self.config, sampling=sampling), batch=self.batch)
        other.set_lyot(self._lyot_shift, self._lyot_rotation_deg)
        if self.aberrations_nm:
            other.set_aberrations(self.aberrations_nm)
        return other
