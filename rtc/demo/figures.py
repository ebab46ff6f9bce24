"""The demo's PNGs: long-exposure PSFs (lambda/D axes, log stretch, colorbar) and Strehl/residual versus time.

Where it sits: after :func:`rtc.demo.run.run_case` and :func:`rtc.demo.run.open_loop_reference`; matplotlib is
the optional ``plot`` extra, so without it the demo says so and writes no PNG. The curves are the same numbers
as the table (:mod:`rtc.demo.report`): the long-exposure curve ends at the table's long-exposure Strehl.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtc.demo.run import CaseResult

__all__ = ["figures", "conditions_title"]

_COLOURS = {"cnn-unmodulated": "tab:blue", "linear-modulated": "tab:red", "linear-unmodulated": "tab:green"}
_LOG_FLOOR = -5.0   # log10 of the PSF, relative to the unaberrated peak: the stretch of every PSF panel


def conditions_title(settings: dict, cond: dict) -> str:
    """One line with the conditions every figure states: config, magnitude, seed, r0, wind, frames."""
    return (f"{cond['config']}: magnitude {settings['magnitude']:g}, seed {settings['seed']}, "
            f"r0 = {100 * cond['r0_m']:.0f} cm at {cond['r0_wavelength_nm']:.0f} nm, "
            f"wind {cond['wind_m_s']:.1f} m/s (Cn²-weighted, {cond['layers']} layers), "
            f"{settings['frames']} frames at {cond['frame_rate_hz'] / 1e3:g} kHz")


def figures(out: Path, results: list[CaseResult], ol: dict, settings: dict, titles: dict[str, str]) -> list[str]:
    """Write ``psfs.png`` and ``strehl_vs_time.png`` into ``out``; returns what was written (or why not)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ["(matplotlib not installed: no PNG figures; pip install '.[plot]')"]
    written = [_strehl_figure(plt, out / "strehl_vs_time.png", results, ol, settings, titles)]
    psf = _psf_figure(plt, out / "psfs.png", results, ol, settings, titles)
    if psf:
        written.append(psf)
    return written


def _strehl_figure(plt, path: Path, results, ol, settings, titles) -> str:
    cond = ol["conditions"]
    ms = 1e3 / cond["frame_rate_hz"]
    lam = cond["science_wavelength_nm"] / 1e3
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, height_ratios=(3, 2),
                                  layout="constrained")
    t_ol = np.asarray(ol["frames"]) * ms
    # open loop dashed and on top: a loop that opened follows it exactly, and must not hide it
    style = {"color": "0.3", "lw": 1, "ls": (0, (4, 3)), "zorder": 5}
    ax.plot(t_ol, ol["strehl"], label="open loop, short exposure", **style)
    ax2.plot(t_ol, ol["resid_rms_nm"], label="open loop", **style)
    for res in results:
        c = _COLOURS.get(res.label, None)
        name = titles.get(res.label, res.label)
        t = np.asarray(res.frames) * ms
        ax.plot(t, res.strehl, lw=0.8, color=c, alpha=0.75, label=f"{name}, short exposure")
        if res.strehl_long:
            ax.plot(np.asarray(res.long_frames) * ms, res.strehl_long, lw=2.2, ls="--", color=c,
                    label=f"{name}, long exposure (ends at {res.strehl_long[-1]:.3f})")
        ax2.plot(t, res.resid_rms_nm, lw=0.9, color=c, label=name)
        if res.trips:   # where the safety interlock opened the loop (the DM was zeroed)
            tt = res.trips[0]["frame"] * ms
            ax.plot([tt], [np.interp(tt, t, res.strehl)], marker="X", ms=9, color=c, ls="none",
                    markeredgecolor="k", label=f"{name}: loop opened by the safety interlock")
            ax2.plot([tt], [np.interp(tt, t, res.resid_rms_nm)], marker="X", ms=9, color=c, ls="none",
                     markeredgecolor="k")
    settle_ms = settings["settle"] * ms
    for a in (ax, ax2):
        a.axvline(settle_ms, color="k", ls=":", lw=1)
        a.grid(alpha=0.3)
    ax.axvline(settle_ms, color="k", ls=":", lw=1, label=f"settle: long exposure from {settle_ms:g} ms")
    ax.set_ylabel(f"Strehl at {lam:g} µm")
    ax.set_ylim(0, 1)
    ax2.set_yscale("log")
    ax2.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax2.yaxis.set_major_formatter(ScalarFormatter())
    ax2.yaxis.set_minor_formatter(NullFormatter())
    ax2.set_ylabel("residual rms (nm OPD)")
    ax2.set_xlabel("time (ms)")
    ax2.set_xlim(0, settings["frames"] * ms)
    fig.suptitle(conditions_title(settings, cond), fontsize=9)
    # legends outside the axes, so no curve is hidden
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax2.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _psf_figure(plt, path: Path, results, ol, settings, titles) -> str | None:
    cond = ol["conditions"]
    panels = []
    if ol.get("psf_long") is not None:
        panels.append(("open loop", ol["psf_long"], ol["strehl_long"]))
    panels += [(titles.get(r.label, r.label), r.long_psf, r.strehl_long[-1]) for r in results if r.psf_count]
    if not any(r.psf_count for r in results):
        return None
    px = cond["lambda_over_d_per_px"]
    lam = cond["science_wavelength_nm"] / 1e3
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels) + 1.2, 4.2), squeeze=False,
                             layout="constrained")
    im = None
    for ax, (name, psf, strehl) in zip(axes[0], panels):
        n = psf.shape[0]
        lo = (-(n // 2) - 0.5) * px   # the optical axis is on pixel n // 2
        hi = (n - n // 2 - 0.5) * px
        im = ax.imshow(np.log10(np.maximum(psf, 10 ** _LOG_FLOOR)), vmin=_LOG_FLOOR, vmax=0, cmap="inferno",
                       origin="lower", extent=(lo, hi, lo, hi), interpolation="nearest")
        ax.set_title(f"{name}\nlong-exposure Strehl {strehl:.3f}", fontsize=9)
        ax.set_xlabel(f"x (λ/D at {lam:g} µm)")
        ax.set_ylabel(f"y (λ/D at {lam:g} µm)")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85,
                 label="log10(intensity / unaberrated peak)")
    fig.suptitle(f"Long-exposure PSFs from {settings['settle'] / cond['frame_rate_hz'] * 1e3:g} ms to the end — "
                 + conditions_title(settings, cond), fontsize=9)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)
