"""`qacits-sim characterize`: the paper's Sect. 2–3 (Table 2, biases, IWA) on the simulator."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import pathlib
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy.optimize import brentq

from qacitsd.estimator import differential_intensities, psf_flux
from qacitsd.logs import configure_logging, get_logger
from qacitsd.model import InnerModel as _Inner
from qacitsd.model import OuterModel as _Outer
from qacitsd.model import (
    QacitsModel,
    default_model_path,
    fit_eq2,
    fit_response,
    save_model,
)
from sim.optics import (
    SAMPLING_PROFILES,
    KeckVortexOptics,
    OpticsConfig,
    OpticsSampling,
    VortexKind,
)

log = get_logger("sim.characterize")

# The paper's numbers (Table 2 ideal model, Sect. 3.2, Fig. 5) and issue 3's acceptance ranges.
PAPER: dict[str, dict[str, Any]] = {
    "outer_a": {"paper": 0.104, "range": (0.090, 0.118)},
    "inner_a": {"paper": 1.013, "range": None},
    "inner_c": {"paper": -0.146, "range": (-0.165, -0.10)},
    "inner_zero_crossing": {"paper": 0.4, "range": (0.33, 0.45)},
    "lyot_bias_4pct": {"paper": 0.12, "range": (0.08, 0.15)},
    "inner_overestimate_factor": {"paper": 1.5, "range": None},
    "bias_scale_k": {"paper": 0.7, "range": None},
    "lyot_residual_max_le_2p5": {"paper": 0.01, "range": (0.0, 0.01)},
    "iwa50_lod": {"paper": 1.4, "range": (1.3, 1.5)},
    "coma_bias_inner": {"paper": 0.15, "range": None},
    "coma_bias_outer": {"paper": "small", "range": None},
}


@dataclass(frozen=True)
class RunPlan:
    """How densely each experiment is sampled (full vs --quick)."""

    sampling: OpticsSampling
    scan_step_lod: float
    lyot_shifts_pct: tuple[float, ...]
    transmission_step_lod: float
    coma_scan_step_lod: float
    convergence: bool
    vector_check: bool


FULL = RunPlan(
    sampling=SAMPLING_PROFILES["default"],
    scan_step_lod=0.025,
    lyot_shifts_pct=(0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0),
    transmission_step_lod=0.05,
    coma_scan_step_lod=0.05,
    convergence=True,
    vector_check=True,
)
QUICK = RunPlan(
    sampling=SAMPLING_PROFILES["fast"],
    scan_step_lod=0.1,
    lyot_shifts_pct=(0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0),
    transmission_step_lod=0.1,
    coma_scan_step_lod=0.1,
    convergence=True,
    vector_check=False,
)

PSF_PATCH_PX = 192  # holds psf_flux's 4 λ/D aperture and its 6–8 λ/D sky annulus


def _pct_key(pct: float) -> str:
    return f"{pct:g}"


class Bench:
    """The simulator plus the estimator's own region and normaliser functions."""

    def __init__(self, optics: KeckVortexOptics):
        self.optics = optics
        n = optics.config.sampling.patch_px
        self.n = n
        self.center = ((n - 1) / 2, (n - 1) / 2)
        self.lod_px = optics.lod_px
        c = (PSF_PATCH_PX - 1) / 2
        psf = optics.offaxis_psf((c, c), PSF_PATCH_PX)
        self.psf_total = 1.0  # images are in units of the total off-axis PSF power
        self.psf_flux = psf_flux(psf, (c, c), self.lod_px)  # what the loop divides by
        self.psf_patch_sum = float(psf.sum())

    def di(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(m, 2) inner and (m, 2) outer ΔI (paper normalisation) of a stack of images."""
        inner, outer = [], []
        for img in images:
            d = differential_intensities(img, self.center, self.lod_px, self.psf_total)
            inner.append(d.inner)
            outer.append(d.outer)
        return np.asarray(inner, dtype=float), np.asarray(outer, dtype=float)

    def di_at(self, tts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ΔI (inner, outer) at each row of tts (m, 2)."""
        return self.di(self.optics.intensities(np.atleast_2d(tts)))


# ------------------------------------------------------------------------------ experiments


def scan_axes(bench: Bench, step_lod: float, max_lod: float = 1.0) -> dict[str, Any]:
    """ΔI inner/outer vs tip-tilt along x and along y, with Eq. 2 fits on |T| ≤ 0.5."""
    t = np.round(np.arange(-max_lod, max_lod + step_lod / 2, step_lod), 10)
    out: dict[str, Any] = {"tt_lod": t.tolist()}
    for axis, k in (("x", 0), ("y", 1)):
        tts = np.zeros((t.size, 2))
        tts[:, k] = t
        inner, outer = bench.di_at(tts)
        o_fit, i_fit = fit_eq2(t, outer[:, k], inner[:, k], max_tt_lod=0.5)
        out[axis] = {
            "di_inner": inner[:, k].tolist(),
            "di_outer": outer[:, k].tolist(),
            "di_inner_cross": inner[:, 1 - k].tolist(),
            "di_outer_cross": outer[:, 1 - k].tolist(),
            "outer": asdict(o_fit),
            "inner": asdict(i_fit),
        }
        log.info("scan", axis=axis, outer_a=o_fit.a, inner_a=i_fit.a, inner_c=i_fit.c)
    return out


def zero_crossing(bench: Bench, axis: int) -> float:
    """T > 0 (λ/D_L) where the inner ΔI along `axis` changes sign (found on the simulator)."""

    def f(t: float) -> float:
        tt = np.zeros((1, 2))
        tt[0, axis] = t
        inner, _ = bench.di_at(tt)
        return float(inner[0, axis])

    return float(brentq(f, 0.2, 0.7, xtol=2e-4))


def lyot_bias(bench: Bench, shifts_pct: tuple[float, ...], outer_gain: np.ndarray,
              inner_c: np.ndarray) -> dict[str, Any]:
    """Outer bias (root of ΔI_outer), inner linear estimate there, and the 0.7-scaled residual."""
    optics = bench.optics
    rows = []
    for pct in shifts_pct:
        optics.set_lyot((pct / 100.0, 0.0))
        tt = np.zeros(2)
        inner = outer = np.zeros(2)
        for _ in range(8):
            inner_s, outer_s = bench.di_at(tt[None])
            inner, outer = inner_s[0], outer_s[0]
            step = outer / outer_gain
            tt = tt - step
            if np.hypot(*step) < 2e-5:
                break
        inner_s, outer_s = bench.di_at(tt[None])
        inner, outer = inner_s[0], outer_s[0]
        inner_est = inner / inner_c
        resid = tt - 0.7 * inner_est
        rows.append({
            "shift_pct": pct,
            "bias": tt.tolist(),
            "bias_abs": float(np.hypot(*tt)),
            "outer_di_left": outer.tolist(),
            "inner_est": inner_est.tolist(),
            "inner_est_abs": float(np.hypot(*inner_est)),
            "residual_0p7": resid.tolist(),
            "residual_0p7_abs": float(np.hypot(*resid)),
        })
        log.info("lyot", shift_pct=pct, bias_lod=rows[-1]["bias_abs"],
                 inner_est_lod=rows[-1]["inner_est_abs"],
                 residual_0p7_lod=rows[-1]["residual_0p7_abs"])
    optics.set_lyot()
    small = [r for r in rows if r["shift_pct"] <= 2.0 + 1e-9]
    b = np.array([r["bias"] for r in small]).ravel()
    i = np.array([r["inner_est"] for r in small]).ravel()
    k = float(b @ i / (i @ i))
    # The paper's factor is the slope ratio of the linear fits (through 0) to bias and estimate.
    s = np.array([r["shift_pct"] for r in small])
    slope_bias = float(s @ np.array([r["bias_abs"] for r in small]) / (s @ s))
    slope_inner = float(s @ np.array([r["inner_est_abs"] for r in small]) / (s @ s))
    for r in rows:
        r["residual_k"] = float(np.hypot(*(np.array(r["bias"]) - k * np.array(r["inner_est"]))))
        r["linear_prediction"] = slope_bias * r["shift_pct"]
    return {"rows": rows, "k": k, "slope_bias_per_pct": slope_bias,
            "slope_inner_per_pct": slope_inner, "slope_ratio": slope_bias / slope_inner}


def coma_effect(bench: Bench, coma_nm: float, outer_a: float, inner_c: float,
                scan_step_lod: float) -> dict[str, Any]:
    """ΔI with coma along x: biases at T = 0 and the scan along x."""
    optics = bench.optics
    optics.set_aberrations({"coma_x": coma_nm})
    t = np.round(np.arange(-1.0, 1.0 + scan_step_lod / 2, scan_step_lod), 10)
    tts = np.c_[t, np.zeros_like(t)]
    inner, outer = bench.di_at(np.vstack([np.zeros((1, 2)), tts]))
    optics.set_aberrations({})
    bias_inner = inner[0] / inner_c
    bias_outer = outer[0] / outer_a
    return {
        "coma_nm": coma_nm,
        "bias_inner": bias_inner.tolist(),
        "bias_outer": bias_outer.tolist(),
        "bias_inner_abs": float(np.hypot(*bias_inner)),
        "bias_outer_abs": float(np.hypot(*bias_outer)),
        "tt_lod": t.tolist(),
        "di_inner": inner[1:, 0].tolist(),
        "di_outer": outer[1:, 0].tolist(),
    }


def other_aberrations(bench: Bench, rms_nm: float, outer_a: float,
                      inner_c: float) -> dict[str, dict[str, float]]:
    """Bias (λ/D_L) at T = 0 of each low-order aberration at rms_nm."""
    optics = bench.optics
    res = {}
    for name in ("defocus", "astig0", "astig45", "coma_x", "coma_y", "trefoil0", "trefoil30"):
        optics.set_aberrations({name: rms_nm})
        inner, outer = bench.di_at(np.zeros((1, 2)))
        res[name] = {"inner": float(np.hypot(*(inner[0] / inner_c))),
                     "outer": float(np.hypot(*(outer[0] / outer_a)))}
    optics.set_aberrations({})
    return res


def _disk_flux(img: np.ndarray, center: tuple[float, float], radius_px: float,
               sub: int = 9) -> float:
    """Flux in a disk (sub-pixel sampled area weights)."""
    x0 = math.floor(center[0] - radius_px - 1)
    y0 = math.floor(center[1] - radius_px - 1)
    x1 = math.ceil(center[0] + radius_px + 2)
    y1 = math.ceil(center[1] + radius_px + 2)
    off = (np.arange(sub) + 0.5) / sub - 0.5
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(float)
    w = np.zeros_like(xx)
    for oy in off:
        for ox in off:
            w += np.hypot(xx + ox - center[0], yy + oy - center[1]) <= radius_px
    return float(np.sum(img[y0:y1, x0:x1] * w) / sub**2)


def transmission(bench: Bench, step_lod: float, max_lod: float = 4.0) -> dict[str, Any]:
    """Off-axis transmission: flux in a 1 λ/D_L-diameter disk on the star, vortex in / out."""
    optics = bench.optics
    c = bench.center
    r = 0.5 * bench.lod_px
    ref = _disk_flux(optics.offaxis_psf(c, bench.n), c, r)
    seps = np.round(np.arange(0.0, max_lod + step_lod / 2, step_lod), 10)
    imgs = optics.intensities(np.c_[seps, np.zeros_like(seps)])
    trans = np.array([_disk_flux(im, (c[0] + s * bench.lod_px, c[1]), r) / ref
                      for s, im in zip(seps, imgs, strict=True)])
    above = np.flatnonzero(trans >= 0.5)
    iwa = math.nan
    if above.size and above[0] > 0:
        j = int(above[0])
        s0, s1, t0, t1 = seps[j - 1], seps[j], trans[j - 1], trans[j]
        iwa = float(s0 + (0.5 - t0) * (s1 - s0) / (t1 - t0))
    log.info("transmission", iwa50_lod=iwa)
    return {"sep_lod": seps.tolist(), "transmission": trans.tolist(), "iwa50_lod": iwa}


def slopes_for(sampling: OpticsSampling, vortex: VortexKind = "scalar+2") -> dict[str, Any]:
    """Outer a, inner a and inner c along x for one sampling, with the propagation cost."""
    optics = KeckVortexOptics(OpticsConfig(sampling=sampling, vortex=vortex))
    bench = Bench(optics)
    t = np.linspace(0.0, 0.5, 6)
    inner, outer = bench.di_at(np.c_[t, np.zeros_like(t)])
    # ΔI is odd in T: mirror the half scan rather than propagate it.
    tt = np.r_[-t[:0:-1], t]
    di_o = np.r_[-outer[:0:-1, 0], outer[:, 0]]
    di_i = np.r_[-inner[:0:-1, 0], inner[:, 0]]
    o_fit, i_fit = fit_eq2(tt, di_o, di_i)
    cost = propagation_cost(optics)
    return {"sampling": asdict(sampling), "outer_a": o_fit.a, "inner_a": i_fit.a,
            "inner_c": i_fit.c, **cost}


def propagation_cost(optics: KeckVortexOptics, repeats: int = 7) -> dict[str, float]:
    """Cost (ms) of one coronagraphic propagation onto the patch: alone, and in a batch of 8.

    The minimum over repeats is quoted (the machine is shared; the minimum is the code's own
    cost), with the median wall time and the process CPU time beside it.
    """
    optics.image((0.1, 0.0))
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        optics.image((0.1, 0.0))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    n = optics.config.sampling.pupil_px
    screens = np.zeros((8, n, n))
    batched = []
    for _ in range(3):
        t0 = time.perf_counter()
        optics.image((0.1, 0.0), phase_screens=screens)
        batched.append((time.perf_counter() - t0) / 8)
    return {"propagation_ms": 1e3 * min(walls),
            "propagation_median_ms": 1e3 * float(np.median(walls)),
            "propagation_cpu_ms": 1e3 * min(cpus),
            "propagation_batched_ms": 1e3 * min(batched)}


def convergence_table(quick: bool) -> dict[str, Any]:
    """Slopes versus sampling, relative to the finest ('converged') profile."""
    variants: list[tuple[str, OpticsSampling]] = []
    ref = SAMPLING_PROFILES["converged"]
    if quick:
        variants = [("fast", SAMPLING_PROFILES["fast"]), ("default", SAMPLING_PROFILES["default"])]
        reference_name = "default"
    else:
        reference_name = "converged"
        variants.append(("converged", ref))
        for n in (128, 192, 256, 384):
            variants.append((f"pupil_px={n}", replace(ref, pupil_px=n)))
        base = replace(ref, pupil_px=256)
        for q in (2, 4, 8, 16, 32, 64, 256):
            variants.append((f"N=256 q={q}", replace(base, vortex_q=q)))
        for ss in (1, 2, 4):
            variants.append((f"N=256 supersample={ss}", replace(base, pupil_supersample=ss)))
        variants.append(("N=256 window=16", replace(base, vortex_window_size=16)))
        variants.append(("N=256 single precision", replace(base, single_precision=True)))
        variants.append(("fast, double precision",
                         replace(SAMPLING_PROFILES["fast"], single_precision=False)))
        variants.append(("default", SAMPLING_PROFILES["default"]))
        variants.append(("precise", SAMPLING_PROFILES["precise"]))
        variants.append(("fast", SAMPLING_PROFILES["fast"]))
        for name, samp in _sim_toml_profiles().items():
            variants.append((f"sim.toml {name}", samp))
    rows = []
    for name, samp in variants:
        r = slopes_for(samp)
        r["name"] = name
        rows.append(r)
        log.info("convergence", variant=name, outer_a=r["outer_a"], inner_c=r["inner_c"],
                 propagation_ms=r["propagation_ms"])
    refrow = next(r for r in rows if r["name"] == reference_name)
    for r in rows:
        for key in ("outer_a", "inner_a", "inner_c"):
            r[f"rel_{key}"] = r[key] / refrow[key] - 1.0
        r["max_rel_slope"] = max(abs(r["rel_outer_a"]), abs(r["rel_inner_c"]))
    return {"reference": reference_name, "rows": rows}


def _sim_toml_profiles() -> dict[str, OpticsSampling]:
    """Sampling profiles of config/sim.toml (stream 5's), to show where they sit."""
    path = default_model_path().parent.parent / "sim.toml"
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
        return {name: OpticsSampling(**p["sampling"])
                for name, p in doc.get("profiles", {}).items() if "sampling" in p}
    except (OSError, tomllib.TOMLDecodeError, TypeError, KeyError):
        return {}


def vector_lyot_check(sampling: OpticsSampling, outer_gain: np.ndarray) -> dict[str, float]:
    """Outer bias with the ideal vector vortex (unpolarised) at 2 % and 4 % Lyot shift."""
    optics = KeckVortexOptics(OpticsConfig(sampling=sampling, vortex="vector"))
    bench = Bench(optics)
    res = {}
    for pct in (2.0, 4.0):
        optics.set_lyot((pct / 100, 0.0))
        _, outer = bench.di_at(np.zeros((1, 2)))
        res[_pct_key(pct)] = float(np.hypot(*(outer[0] / outer_gain)))
    return res


# ------------------------------------------------------------------------------ model file


def build_model(scan: dict[str, Any], bench: Bench, sampling: OpticsSampling,
                vortex: str) -> QacitsModel:
    """Model calibrated on the simulator, ΔI normalised by psf_flux (what the loop uses)."""
    f = bench.psf_flux
    t = np.asarray(scan["tt_lod"])
    fits = []
    tts, dis = [], []
    for axis, k in (("x", 0), ("y", 1)):
        d_o = np.asarray(scan[axis]["di_outer"]) / f
        d_i = np.asarray(scan[axis]["di_inner"]) / f
        fits.append(fit_eq2(t, d_o, d_i, max_tt_lod=0.5))
        tt = np.zeros((t.size, 2))
        tt[:, k] = t
        di = np.zeros((t.size, 2))
        di[:, k] = d_o
        di[:, 1 - k] = np.asarray(scan[axis]["di_outer_cross"]) / f
        tts.append(tt)
        dis.append(di)
    (ox, ix), (oy, iy) = fits

    def mean(a: float, b: float) -> float:
        return 0.5 * (a + b)

    outer = _Outer(a=mean(ox.a, oy.a), b=mean(ox.b, oy.b),
                   sigma_a=max(ox.sigma_a, oy.sigma_a, abs(ox.a - oy.a) / 2),
                   sigma_b=max(ox.sigma_b, oy.sigma_b))
    inner = _Inner(a=mean(ix.a, iy.a), b=mean(ix.b, iy.b), c=mean(ix.c, iy.c),
                   x0=mean(ix.x0, iy.x0),
                   sigma_a=max(ix.sigma_a, iy.sigma_a, abs(ix.a - iy.a) / 2),
                   sigma_b=max(ix.sigma_b, iy.sigma_b),
                   sigma_c=max(ix.sigma_c, iy.sigma_c, abs(ix.c - iy.c) / 2),
                   sigma_x0=max(ix.sigma_x0, iy.sigma_x0))
    response = fit_response(np.vstack(tts), np.vstack(dis), max_tt_lod=0.5).response
    s = sampling
    return QacitsModel(
        outer=outer,
        inner=inner,
        normaliser=("qacitsd.estimator.psf_flux (r = 4 λ/D_L, sky annulus 6–8 λ/D_L) of the "
                    f"simulated off-axis PSF; it holds {f:.4f} of the total off-axis power"),
        source=(f"qacits-sim characterize {_git_rev()} on {dt.date.today().isoformat()}: "
                f"sim.optics Keck/NIRC2 L′, vortex {vortex}, pupil_px={s.pupil_px}, "
                f"supersample={s.pupil_supersample}, q={s.vortex_q}, "
                f"scaling={s.vortex_scaling_factor}, window={s.vortex_window_size}; "
                "Eq. 2 fits on |T| ≤ 0.5 λ/D_L, mean of the x and y scans"),
        response=response,
        notes={
            "outer_a_x": f"{ox.a:.5f}", "outer_a_y": f"{oy.a:.5f}",
            "inner_c_x": f"{ix.c:.5f}", "inner_c_y": f"{iy.c:.5f}",
            "paper_normalised_outer_a": f"{outer.a * f:.5f}",
            "paper_normalised_inner_c": f"{inner.c * f:.5f}",
            "psf_flux_fraction": f"{f:.5f}",
        },
    )


def _git_rev() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5, cwd=pathlib.Path(__file__).parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ------------------------------------------------------------------------------ plots


def make_plots(res: dict[str, Any], optics: KeckVortexOptics, out: pathlib.Path) -> list[str]:
    """PNG figures in the style of the paper's Figs. 1, 3, 4, 5, 8, 9, 10."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def save(fig: Any, name: str) -> None:
        p = out / name
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        files.append(str(p))

    n = optics.config.sampling.pupil_px
    fig, ax = plt.subplots(1, 2, figsize=(8, 4))
    ax[0].imshow(np.asarray(optics.aperture).reshape(n, n), origin="lower", cmap="gray")
    ax[0].set_title("entrance pupil")
    ax[1].imshow(np.asarray(optics.lyot_stop).reshape(n, n), origin="lower", cmap="gray")
    ax[1].set_title("Lyot stop")
    save(fig, "fig1_pupils.png")

    scan = res["scan"]
    t = np.asarray(scan["tt_lod"])
    fig, axs = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, axis in zip(axs, ("x", "y"), strict=True):
        d = scan[axis]
        ax.plot(t, d["di_inner"], "b-", label="inner")
        ax.plot(t, d["di_outer"], "r--", label="outer")
        tl = np.linspace(-0.5, 0.5, 50)
        ax.plot(tl, d["outer"]["a"] * tl + d["outer"]["b"], "m-.", lw=0.8, label="outer fit")
        u = tl - d["inner"]["x0"]
        ax.plot(tl, ((d["inner"]["a"] * u + d["inner"]["b"]) * u + d["inner"]["c"]) * u,
                "c:", lw=1.2, label="inner Eq. 2 fit")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel(f"tip-tilt along {axis} (λ/D_L)")
        ax.set_title(f"ΔI_{axis} (normalised by the total off-axis PSF power)")
        ax.legend(fontsize=8)
    save(fig, "fig3_ideal_model.png")

    fig, axs = plt.subplots(1, 3, figsize=(12, 4))
    imgs = optics.intensities(np.array([[0.1, 0], [0.16, 0], [0.38, 0]]))
    for ax, img, tt in zip(axs, imgs, (0.1, 0.16, 0.38), strict=True):
        ax.imshow(img / img.max(), origin="lower", cmap="inferno")
        c = (img.shape[0] - 1) / 2
        for r in (1.6, 2.7):
            ax.add_patch(plt.Circle((c, c), r * optics.lod_px, fill=False, ls=":", color="w"))
        ax.set_title(f"T = {tt} λ/D_L along x")
    save(fig, "fig4_images.png")

    tr = res["transmission"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(tr["sep_lod"], tr["transmission"], "k-")
    ax.axhline(0.5, color="gray", lw=0.5)
    ax.axvline(tr["iwa50_lod"], color="r", lw=0.8, label=f"50 % at {tr['iwa50_lod']:.2f} λ/D_L")
    ax.set_xlabel("separation (λ/D_L)")
    ax.set_ylabel("transmission (1 λ/D_L disk)")
    ax.legend()
    save(fig, "fig5_transmission.png")

    co = res["coma"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(t, scan["x"]["di_inner"], "b-", label="inner, no coma")
    ax.plot(t, scan["x"]["di_outer"], "r-", label="outer, no coma")
    ax.plot(co["tt_lod"], co["di_inner"], "b--", label=f"inner, {co['coma_nm']:g} nm coma")
    ax.plot(co["tt_lod"], co["di_outer"], "r--", label=f"outer, {co['coma_nm']:g} nm coma")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("tip-tilt along x (λ/D_L)")
    ax.set_ylabel("ΔI_x")
    ax.legend(fontsize=8)
    save(fig, "fig9_coma.png")

    ly = res["lyot"]
    s = [0.0] + [r["shift_pct"] for r in ly["rows"]]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(s, [0.0] + [r["bias_abs"] for r in ly["rows"]], "rx", label="outer bias")
    ax.plot(s, [0.0] + [r["inner_est_abs"] for r in ly["rows"]], "b^", label="inner estimate")
    ax.plot(s, [0.0] + [0.7 * r["inner_est_abs"] for r in ly["rows"]], "cs",
            label="0.7 × inner estimate")
    ss = np.linspace(0, 4, 20)
    ax.plot(ss, ly["slope_bias_per_pct"] * ss, "r--", lw=0.7)
    ax.plot(ss, ly["slope_inner_per_pct"] * ss, "b--", lw=0.7)
    ax.set_xlabel("Lyot stop shift (% of the 10.93 m pupil)")
    ax.set_ylabel("|bias| (λ/D_L)")
    ax.legend(fontsize=8)
    save(fig, "fig11_lyot_bias.png")

    conv = res.get("convergence")
    if conv:
        fig, ax = plt.subplots(figsize=(8, 4))
        names = [r["name"] for r in conv["rows"]]
        x = np.arange(len(names))
        ax.bar(x - 0.2, [100 * r["rel_outer_a"] for r in conv["rows"]], 0.4, label="outer a")
        ax.bar(x + 0.2, [100 * r["rel_inner_c"] for r in conv["rows"]], 0.4, label="inner c")
        ax.axhspan(-2, 2, color="g", alpha=0.1)
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
        ax.set_ylabel(f"% from '{conv['reference']}'")
        ax.legend()
        save(fig, "convergence.png")
    return files


# ------------------------------------------------------------------------------ report


def _in_range(value: Any, rng: tuple[float, float] | None) -> str:
    if rng is None or not isinstance(value, int | float) or math.isnan(value):
        return ""
    return "ok" if rng[0] <= value <= rng[1] else "OUT"


def table(summary: dict[str, Any]) -> str:
    """Paper-vs-simulator table (plain text)."""
    lines = [f"{'quantity':30s} {'paper':>10s} {'simulator':>12s} {'target':>18s}  check"]
    rows = [
        ("outer a", "outer_a"), ("inner a", "inner_a"), ("inner c", "inner_c"),
        ("inner zero crossing (λ/D_L)", "inner_zero_crossing"),
        ("Lyot bias at 4 % (λ/D_L)", "lyot_bias_4pct"),
        ("inner/bias slope ratio", "inner_overestimate_factor"),
        ("best scale k (≤ 2 %)", "bias_scale_k"),
        ("max 0.7-residual ≤ 2.5 %", "lyot_residual_max_le_2p5"),
        ("50 % transmission (λ/D_L)", "iwa50_lod"),
        ("70 nm coma bias, inner", "coma_bias_inner"),
        ("70 nm coma bias, outer", "coma_bias_outer"),
    ]
    for label, key in rows:
        p = PAPER[key]
        v = summary.get(key, math.nan)
        rng = p["range"]
        rtxt = f"{rng[0]:g} … {rng[1]:g}" if rng else ""
        vtxt = f"{v:.4f}" if isinstance(v, float) else str(v)
        lines.append(f"{label:30s} {p['paper']!s:>10s} {vtxt:>12s} {rtxt:>18s}  "
                     f"{_in_range(v, rng)}")
    lines.append(f"{'outer a (psf_flux normaliser)':30s} {'':>10s} "
                 f"{summary['outer_a_loop']:12.4f}")
    lines.append(f"{'inner c (psf_flux normaliser)':30s} {'':>10s} "
                 f"{summary['inner_c_loop']:12.4f}")
    return "\n".join(lines)


def run(plan: RunPlan, vortex: VortexKind, out: pathlib.Path) -> dict[str, Any]:
    """All experiments; returns the full result document (summary under 'summary')."""
    t_start = time.perf_counter()
    optics = KeckVortexOptics(OpticsConfig(sampling=plan.sampling, vortex=vortex))
    bench = Bench(optics)
    log.info("start", sampling=asdict(plan.sampling), vortex=vortex,
             psf_flux_fraction=bench.psf_flux)
    res: dict[str, Any] = {"sampling": asdict(plan.sampling), "vortex": vortex,
                           "psf_flux_fraction": bench.psf_flux,
                           "psf_patch_fraction": bench.psf_patch_sum,
                           "lod_px": bench.lod_px, "lod_mas": optics.lod_mas}
    res["propagation_cost"] = {
        "default" if plan.sampling == SAMPLING_PROFILES["default"] else "run": propagation_cost(
            optics)}
    scan = scan_axes(bench, plan.scan_step_lod)
    res["scan"] = scan
    outer_gain = np.array([scan["x"]["outer"]["a"], scan["y"]["outer"]["a"]])
    inner_c = np.array([scan["x"]["inner"]["c"], scan["y"]["inner"]["c"]])
    zc = [zero_crossing(bench, 0), zero_crossing(bench, 1)]
    res["zero_crossing"] = {"x": zc[0], "y": zc[1]}
    log.info("zero crossing", x=zc[0], y=zc[1])
    res["lyot"] = lyot_bias(bench, plan.lyot_shifts_pct, outer_gain, inner_c)
    res["coma"] = coma_effect(bench, 70.0, float(outer_gain.mean()), float(inner_c.mean()),
                              plan.coma_scan_step_lod)
    res["aberrations_70nm"] = other_aberrations(bench, 70.0, float(outer_gain.mean()),
                                                float(inner_c.mean()))
    res["transmission"] = transmission(bench, plan.transmission_step_lod)
    if plan.vector_check:
        res["vector_lyot_bias"] = vector_lyot_check(plan.sampling, outer_gain)
    if plan.convergence:
        res["convergence"] = convergence_table(quick=plan is QUICK)
        res["propagation_cost"].update({
            r["name"]: {k: r[k] for k in ("propagation_ms", "propagation_median_ms",
                                          "propagation_cpu_ms", "propagation_batched_ms")}
            for r in res["convergence"]["rows"] if r["name"] in ("fast", "default")})
    model = build_model(scan, bench, plan.sampling, vortex)
    res["model"] = {"outer": asdict(model.outer), "inner": asdict(model.inner)}
    f = bench.psf_flux
    rows = res["lyot"]["rows"]
    summary: dict[str, Any] = {
        "outer_a": float(outer_gain.mean()),
        "outer_a_x": float(outer_gain[0]), "outer_a_y": float(outer_gain[1]),
        "inner_a": 0.5 * (scan["x"]["inner"]["a"] + scan["y"]["inner"]["a"]),
        "inner_c": float(inner_c.mean()),
        "inner_c_x": float(inner_c[0]), "inner_c_y": float(inner_c[1]),
        "inner_zero_crossing": float(np.mean(zc)),
        "outer_a_loop": float(outer_gain.mean()) / f,
        "inner_a_loop": 0.5 * (scan["x"]["inner"]["a"] + scan["y"]["inner"]["a"]) / f,
        "inner_c_loop": float(inner_c.mean()) / f,
        "psf_flux_fraction": f,
        "lyot_bias": {_pct_key(r["shift_pct"]): r["bias_abs"] for r in rows},
        "lyot_inner_estimate": {_pct_key(r["shift_pct"]): r["inner_est_abs"] for r in rows},
        "lyot_residual_after_0p7": {_pct_key(r["shift_pct"]): r["residual_0p7_abs"]
                                    for r in rows},
        "lyot_residual_after_k": {_pct_key(r["shift_pct"]): r["residual_k"] for r in rows},
        "lyot_bias_4pct": next((r["bias_abs"] for r in rows if r["shift_pct"] == 4.0),
                               math.nan),
        "lyot_bias_linearity_2pct": (
            next(r["bias_abs"] for r in rows if r["shift_pct"] == 2.0)
            / (2 * next(r["bias_abs"] for r in rows if r["shift_pct"] == 1.0))),
        "lyot_residual_max_le_2p5": max(r["residual_0p7_abs"] for r in rows
                                        if r["shift_pct"] <= 2.5 + 1e-9),
        "bias_scale_k": res["lyot"]["k"],
        "inner_overestimate_factor": 1.0 / res["lyot"]["slope_ratio"],
        "iwa50_lod": res["transmission"]["iwa50_lod"],
        "coma_bias_inner": res["coma"]["bias_inner_abs"],
        "coma_bias_outer": res["coma"]["bias_outer_abs"],
        "vortex": vortex,
        "sampling": asdict(plan.sampling),
    }
    if "vector_lyot_bias" in res:
        summary["vector_lyot_bias"] = res["vector_lyot_bias"]
    if "convergence" in res:
        d = next(r for r in res["convergence"]["rows"] if r["name"] == "default")
        summary["default_sampling_max_rel_slope"] = d["max_rel_slope"]
        summary["convergence_reference"] = res["convergence"]["reference"]
    summary["propagation_cost_ms"] = res["propagation_cost"]
    summary["wall_time_s"] = time.perf_counter() - t_start
    res["summary"] = summary
    res["_model_obj"] = model
    res["plots"] = make_plots(res, optics, out)
    return res


def main(argv: list[str] | None = None) -> int:
    """Entry point of `qacits-sim characterize`."""
    p = argparse.ArgumentParser(prog="qacits-sim characterize", description=__doc__)
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("build/characterize"),
                   help="directory for the PNG plots, characterize.json and the model copy")
    p.add_argument("--quick", action="store_true", help="coarse sampling and scans (CI)")
    p.add_argument("--vortex", choices=["scalar+2", "scalar-2", "vector"], default="scalar+2")
    p.add_argument("--model-out", type=pathlib.Path, default=None,
                   help="where to write the model (default: config/models/keck-nirc2-lp.toml "
                        "for a full run; nowhere but --out for --quick)")
    p.add_argument("--no-write-model", action="store_true",
                   help="do not write the model outside --out")
    p.add_argument("--log-level", default="info")
    args = p.parse_args(argv)
    configure_logging(args.log_level)
    out: pathlib.Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    plan = QUICK if args.quick else FULL
    res = run(plan, args.vortex, out)
    model = res.pop("_model_obj")
    save_model(model, out / "keck-nirc2-lp.toml")
    target = args.model_out
    if target is None and not args.quick and args.vortex == "scalar+2":
        target = default_model_path()
    if target is not None and not args.no_write_model:
        save_model(model, target)
        log.info("model written", path=str(target))
        res["summary"]["model_path"] = str(target)
    (out / "characterize.json").write_text(json.dumps(res, indent=1, default=float) + "\n",
                                           encoding="utf-8")
    text = table(res["summary"])
    if args.json:
        sys.stderr.write(text + "\n")
        sys.stdout.write(json.dumps(res["summary"], default=float) + "\n")
    else:
        sys.stdout.write(text + "\n")
        sys.stdout.write(f"plots and characterize.json in {out}\n")
    return 0
