"""What a demo run prints and draws: the per-case summary row, the table, the Strehl and PSF figures.

Where it sits: after :func:`rtc.demo.run.run_case` has collected a case's science-camera series and latency.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtc.demo.run import CaseResult

__all__ = ["summarise", "figures", "table"]


def summarise(res: CaseResult, frames: int) -> dict:
    half = [i for i, f in enumerate(res.frames) if f >= frames // 3]
    pick = (lambda xs: [xs[i] for i in half]) if half else (lambda xs: xs)
    tot = res.latency.get("stages", {}).get("total", {}) if res.latency else {}
    inf = res.latency.get("stages", {}).get("inference", {}) if res.latency else {}
    peak = None
    if res.psf_sum is not None and res.psf_count:
        peak = float((res.psf_sum / res.psf_count).max())
    return {
        "case": res.label,
        "strehl_short_median": float(np.median(pick(res.strehl))) if res.strehl else None,
        "strehl_long_sim": res.strehl_long[-1] if res.strehl_long else None,
        "strehl_long_settled": peak,
        "resid_rms_nm_median": float(np.median(pick(res.resid_rms_nm))) if res.resid_rms_nm else None,
        "latency_median_us": tot.get("median_us"), "latency_p99_us": tot.get("p99_us"),
        "inference_median_us": inf.get("median_us"),
        "frames_processed": res.latency.get("frames") if res.latency else None,
        "missed_frames": res.latency.get("missed_frames") if res.latency else None,
        "wall_s": round(res.wall_s, 1),
    }


def figures(out: Path, results: list[CaseResult], ol: dict) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ["(matplotlib not installed: no PNG figures; pip install '.[plot]')"]
    written = []
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ol["frames"], ol["strehl"], color="0.6", lw=1, label="open loop")
    for res, colour in zip(results, ("tab:blue", "tab:red", "tab:green")):
        ax.plot(res.frames, res.strehl, lw=1, color=colour, label=f"{res.label} (short exposure)")
        ax.plot(res.frames, res.strehl_long, lw=2, ls="--", color=colour, label=f"{res.label} (long exposure)")
    ax.set_xlabel("frame (2 kHz)")
    ax.set_ylabel("Strehl at 1.6 µm")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "strehl_vs_time.png", dpi=120)
    plt.close(fig)
    written.append(str(out / "strehl_vs_time.png"))
    psfs = [(r.label, r.psf_sum / r.psf_count) for r in results if r.psf_sum is not None and r.psf_count]
    if psfs:
        fig, axes = plt.subplots(1, len(psfs), figsize=(4 * len(psfs), 4), squeeze=False)
        for ax, (label, psf) in zip(axes[0], psfs):
            ax.imshow(np.log10(np.maximum(psf, 1e-5)), vmin=-4, vmax=0, cmap="inferno")
            ax.set_title(f"{label}: long exposure, peak {psf.max():.2f}")
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(out / "psfs.png", dpi=120)
        plt.close(fig)
        written.append(str(out / "psfs.png"))
    return written


def table(rows: list[dict], ol: dict) -> str:
    head = ("case", "Strehl short", "Strehl long", "resid nm", "frame->DM p50 us", "p99 us", "infer p50 us",
            "missed")
    lines = ["  ".join(f"{h:>16}" for h in head)]
    ol_s = float(np.median(ol["strehl"])) if ol["strehl"] else float("nan")
    ol_r = float(np.median(ol["resid_rms_nm"])) if ol["resid_rms_nm"] else float("nan")
    lines.append("  ".join(f"{v:>16}" for v in ("open loop", f"{ol_s:.3f}", "-", f"{ol_r:.1f}", "-", "-", "-", "-")))

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    for r in rows:
        vals = (r["case"], fmt(r["strehl_short_median"], ".3f"), fmt(r["strehl_long_settled"], ".3f"),
                fmt(r["resid_rms_nm_median"], ".1f"), fmt(r["latency_median_us"], ".0f"),
                fmt(r["latency_p99_us"], ".0f"), fmt(r["inference_median_us"], ".0f"), fmt(r["missed_frames"], "d"))
        lines.append("  ".join(f"{v:>16}" for v in vals))
    return "\n".join(lines)
