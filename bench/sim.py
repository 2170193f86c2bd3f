"""Benchmark of the simulated observatory: frame times, memory, estimate scatter, true slope.

Frame times and peak RSS on the full profile (the L′ band included); the scatter of the outer
estimate with the star held on the centre (issue 11 item 5: science and optimisation frames,
mean over seeds, next to the paper's 2.0 / 2.8 mas); the true outer slope of the scenario
against the model file's (item 9).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# Run as `python bench/sim.py`, this file's directory comes first on sys.path and its own name
# would shadow the `sim` package: drop it before importing the simulator.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

from qacitsd.core.estimator import differential_intensities
from qacitsd.runtime.logs import configure_logging
from qacitsd.runtime.model_file import load_model
from qacitsd.runtime.paths import default_model_path, source_root
from sim.config import load_scenario, load_sim_config
from sim.experiments import outer_scatter, scenario_outer_slope
from sim.world import World

TARGETS = {"opt_frame_median_s": 0.2, "sci_frame_median_s": 0.5, "peak_rss_mb": 1500.0,
           "scatter_max_mas": 2.0}
# The paper's mean in-sequence std of the closed-loop outer estimates, Oct 2015 (x, y), mas:
# estimator noise plus drift, loop lag and deadband. Noise alone must stay below it.
PAPER_IN_SEQUENCE_STD_MAS = (2.0, 2.8)


def _peak_rss_mb() -> float:
    # ru_maxrss is KiB on Linux (bytes on macOS)
    scale = 1.0 / 1024.0 if sys.platform != "darwin" else 1.0 / 1024.0**2
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale


def _time_frames(world: World, settings: Any, n: int,
                 t0: float) -> tuple[list[float], list[float], float]:
    """Wall and CPU (all threads) seconds per frame; CPU time is less hurt by a busy machine."""
    wall, cpu = [], []
    t = t0
    for _ in range(n):
        start, start_cpu = time.perf_counter(), time.process_time()
        ex = world.expose(t, settings)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        t += ex.duration_s
    return wall, cpu, t


def _propagation_ms(world: World, n: int) -> tuple[list[float], list[float]]:
    """Wall and CPU ms of one coronagraphic propagation (one field, one AO screen)."""
    o = world.optics
    p = world.profile.sampling.patch_px
    screens = world.ao_screens(0.0, 1.0, 1)
    wall, cpu = [], []
    for _ in range(n):
        start, start_cpu = time.perf_counter(), time.process_time()
        o.intensities(np.array([[0.05, -0.03]]), phase_screens=screens, coronagraph=True,
                      patch_px=p)
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return wall, cpu


def _di_noise(cfg: Any, profile: str, realisations: int, n_frames: int) -> dict[str, float]:
    """Frame-to-frame rms of the outer and inner ΔI of science frames (no photon noise).

    Noise-free rates of 0.5 s × 50 frames on the held star, rendered with a given number M of
    AO realisations: the averaging law makes the speckle noise that of T/τ_AO realisations,
    whatever M (only the fidelity changes).
    """
    sc = load_scenario("keck-oct2015")
    d = sc.disturbances.model_copy(update={"ao_realisations": realisations,
                                           "jitter_rms_mas": 0.0, "drift_enabled": False})
    star = sc.star.model_copy(update={"initial_offset_lod": (0.0, 0.0)})
    sc = sc.model_copy(update={"disturbances": d, "star": star, "name": "bench-di"})
    w = World(cfg, sc, profile=profile)
    s = w.configure(0.5, 50, 1024, 2)
    x0, y0 = s.origin_px
    t = 0.0
    outer, inner = [], []
    for _ in range(n_frames):
        rate, info = w.render_rate(t, s)
        sky = w.sky_rate(s, t + 0.5 * info["t_int_s"])
        vc = (info["vortex_px"][0] - x0, info["vortex_px"][1] - y0)
        di = differential_intensities(rate, vc, w.lod_px, w.star_rate_e_per_s, sky=sky)
        outer.append(di.outer)
        inner.append(di.inner)
        t += w.exposure_duration_s(s)
    o = np.asarray(outer)
    i = np.asarray(inner)
    a_outer = 0.104  # paper's ideal outer slope, only to express the noise in λ/D_L and mas
    lod_mas = w.lod_px * cfg.instrument.pixel_scale_mas
    sd_outer = float(np.sqrt(np.mean(o.std(axis=0, ddof=1) ** 2)))
    return {
        "realisations": realisations,
        "frames": n_frames,
        "di_outer_rms": sd_outer,
        "di_inner_rms": float(np.sqrt(np.mean(i.std(axis=0, ddof=1) ** 2))),
        "tt_outer_rms_mas": sd_outer / a_outer * lod_mas,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print a table and write bench/results/sim.json."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="full")
    ap.add_argument("--scenario", default="keck-oct2015")
    ap.add_argument("--frames", type=int, default=8, help="timed frames of each kind")
    ap.add_argument("--di-frames", type=int, default=8, help="frames for the ΔI noise")
    ap.add_argument("--seeds", type=int, default=5, help="seeds for the estimate scatter")
    ap.add_argument("--scatter-frames", type=int, default=10,
                    help="frames per seed for the estimate scatter")
    ap.add_argument("--out", type=Path, default=source_root() / "bench" / "results" / "sim.json")
    args = ap.parse_args(argv)
    configure_logging("warning")

    cfg = load_sim_config()
    world = World(cfg, load_scenario(args.scenario), profile=args.profile)
    opt = world.configure(0.2, 10, 512, 2)
    sci = world.configure(0.5, 50, 1024, 2)
    start = time.perf_counter()
    world.expose(0.0, opt)  # builds optics, far halo, sky maps, detector
    warm_s = time.perf_counter() - start
    world.expose(20.0, sci)
    load_start = os.getloadavg()[0]
    # Propagations, optimisation and science frames interleaved: the ratios of one run see
    # the same machine (its load drifts).
    prop, prop_cpu, opt_times, opt_cpu, sci_times, sci_cpu = [], [], [], [], [], []
    t = 100.0
    for _ in range(args.frames):
        pw, pc = _propagation_ms(world, 2)
        prop += pw
        prop_cpu += pc
        w, c, t = _time_frames(world, opt, 1, t)
        opt_times += w
        opt_cpu += c
        w, c, t = _time_frames(world, sci, 1, t)
        sci_times += w
        sci_cpu += c
    n_opt, n_sci = world.realisations_for(opt), world.realisations_for(sci)
    # The simulator's own footprint: one World after its frames (what qacits-sim holds).
    rss_world_mb = _peak_rss_mb()
    del world
    noise = [_di_noise(cfg, args.profile, n, args.di_frames) for n in sorted({1, n_opt, n_sci})]
    model = load_model(default_model_path())
    seeds = tuple(range(1, args.seeds + 1))
    sci_scatter = outer_scatter(cfg, model, scenario_name=args.scenario, profile=args.profile,
                                seeds=seeds, itime_s=0.5, coadds=50, subarray=1024,
                                n_frames=args.scatter_frames)
    opt_scatter = outer_scatter(cfg, model, scenario_name=args.scenario, profile=args.profile,
                                seeds=seeds, itime_s=0.2, coadds=10, subarray=512,
                                n_frames=args.scatter_frames)
    slope = scenario_outer_slope(cfg, scenario_name=args.scenario, profile=args.profile)
    slope_ratio = slope["outer_a"] / model.outer.a

    prop_s = statistics.median(prop) / 1e3
    prop_cpu_s = statistics.median(prop_cpu) / 1e3
    result = {
        # a frame's cost over its optics': realisations × one propagation (issue 18: ≤ 1.5)
        "sci_frame_over_propagations": statistics.median(sci_times) / (n_sci * prop_s),
        "opt_frame_over_propagations": statistics.median(opt_times) / (n_opt * prop_s),
        "sci_frame_over_propagations_cpu": statistics.median(sci_cpu) / (n_sci * prop_cpu_s),
        "opt_frame_over_propagations_cpu": statistics.median(opt_cpu) / (n_opt * prop_cpu_s),
        "propagations_note": ("the speckle split (sim.optics.speckle_terms) propagates two "
                              "fields a realisation, its coherent and its residual one: "
                              "2 × realisations propagations a frame"),
        "opt_frame_median_s": statistics.median(opt_times),
        "sci_frame_median_s": statistics.median(sci_times),
        "peak_rss_mb": rss_world_mb,
        "peak_rss_mb_whole_bench": _peak_rss_mb(),
        "science_scatter_mas": sci_scatter["std_mas"],
        "optimization_scatter_mas": opt_scatter["std_mas"],
        "seeds": list(seeds),
        "outer_slope_truth_over_model": slope_ratio,
        "outer_slope_truth": slope["outer_a"],
        "outer_slope_model": model.outer.a,
        "outer_slope_truth_fits": {k: {"slope": v["slope"], "offset": v["offset"]}
                                   for k, v in slope["fits"].items()},
        "scatter_per_seed_mas": {"science": sci_scatter["per_seed_std_mas"],
                                 "optimization": opt_scatter["per_seed_std_mas"]},
        "scatter_frames_per_seed": args.scatter_frames,
        "scatter_note": ("std of the outer estimate (qacitsd.core.estimator, model file) over "
                         "consecutive frames, drift off, star held on the true centre, sky "
                         "frame taken before the sequence, F_psf from an off-axis PSF frame; "
                         "mean of the per-seed stds"),
        "paper_in_sequence_std_mas": list(PAPER_IN_SEQUENCE_STD_MAS),
        "propagation_median_ms": statistics.median(prop),
        "propagation_cpu_median_ms": statistics.median(prop_cpu),
        "propagation_per_realisation_note": "one coronagraphic propagation, one AO screen",
        "opt_frame_cpu_median_s": statistics.median(opt_cpu),
        "sci_frame_cpu_median_s": statistics.median(sci_cpu),
        "first_frame_s": warm_s,
        "opt_frame_times_s": opt_times,
        "sci_frame_times_s": sci_times,
        "profile": args.profile,
        "scenario": args.scenario,
        "ao_realisations_opt": n_opt,
        "ao_realisations_sci": n_sci,
        "sampling": cfg.profile(args.profile).sampling.model_dump(),
        "broadband": cfg.profile(args.profile).broadband,
        "di_noise_per_frame": noise,
        "targets": TARGETS,
        "machine": {"python": platform.python_version(), "nproc": os.cpu_count(),
                    "load_average_1min_at_start": load_start,
                    "load_average_1min_at_end": os.getloadavg()[0]},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")

    rows = [
        ("optimisation frame (512 px, 0.2 s × 10), median", f"{result['opt_frame_median_s']:.3f} s",
         f"≤ {TARGETS['opt_frame_median_s']} s"),
        ("science frame (1024 px, 0.5 s × 50), median", f"{result['sci_frame_median_s']:.3f} s",
         f"≤ {TARGETS['sci_frame_median_s']} s"),
        ("optimisation frame, CPU time (all threads), median",
         f"{result['opt_frame_cpu_median_s']:.3f} s", ""),
        ("science frame, CPU time (all threads), median",
         f"{result['sci_frame_cpu_median_s']:.3f} s", ""),
        ("peak RSS", f"{result['peak_rss_mb']:.0f} MB", f"≤ {TARGETS['peak_rss_mb']:.0f} MB"),
        ("one coronagraphic propagation, median", f"{result['propagation_median_ms']:.1f} ms", ""),
        ("science frame / (realisations × propagation)",
         f"{result['sci_frame_over_propagations']:.2f}", "≤ 1.5 (split: 2 a realisation)"),
        ("optimisation frame / (realisations × propagation)",
         f"{result['opt_frame_over_propagations']:.2f}", "≤ 1.5 (split: 2 a realisation)"),
        ("first frame (builds caches)", f"{warm_s:.2f} s", ""),
    ]
    for nz in noise:
        rows.append((f"ΔI outer rms per science frame, M = {nz['realisations']} rendered",
                     f"{nz['di_outer_rms']:.2e} (≈ {nz['tt_outer_rms_mas']:.2f} mas)", ""))
    px, py = PAPER_IN_SEQUENCE_STD_MAS
    for label, sc in (("science", sci_scatter), ("optimisation", opt_scatter)):
        rows.append((f"outer estimate std, {label} frames, {len(seeds)} seeds (x, y)",
                     f"{sc['std_mas'][0]:.2f}, {sc['std_mas'][1]:.2f} mas",
                     f"≤ {TARGETS['scatter_max_mas']} (paper {px}, {py})"))
    rows.append((f"true outer slope of {args.scenario} / model file's",
                 f"{slope_ratio:.3f}", "paper: on sky 1.05 / 1.09 of its ideal"))
    print(f"qacits-sim benchmark — profile {args.profile}, AO realisations per frame: "
          f"{n_opt} (opt), {n_sci} (sci); scenario {args.scenario}")
    for name, value, target in rows:
        print(f"  {name:<52} {value:>24}  {target}")
    print(f"  (load average {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end, "
          f"on {os.cpu_count()} cores: other work on the machine inflates wall times)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
