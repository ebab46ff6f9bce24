"""One case of ``rtc bench operator``: ``rtc run`` against ``rtc sim`` in lockstep, driven as an operator drives it.

The case's two processes share a private stream directory. The simulator runs on the lockstep clock (each frame
waits for the daemon's DM command: exact loop timing on any machine) with its science long exposure from
``settle`` on and writes its summary (``rtc sim --summary``: on-axis long-exposure Strehl, tip-tilt, high-order
and pointing); the daemon runs the shipped loop config of the case's system with the case's keys set
(``--set``), the loop closed from the first frame. This process sends the case's control requests through the
daemon's socket when the daemon's frame count reaches their frame (:class:`Action`: ``gains optimise``,
``predictor fit`` then ``on``, ``shadow load``, ``handover``, ``stats``), reads the tools' states at the end, and
stops the daemon once the simulator is done. A request lands within a few tens of frames of its frame (the
status is polled): the simulated loop does not wait for it, as a bench does not.

An NCPA case (``science.ncpa_nm``) gives the daemon the zeropoint an operator would calibrate for it: the NCPA
map projected on the loop's modes, sign flipped (:attr:`sim_hw.simbench.SimBench.ncpa_opd_nm`), in a
``controller.factors`` file.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtc.procs import private_shm_dir, python_rtc, stop_process
from rtc.paths import CONFIGS_DIR, MODELS_DIR, SOURCE_ROOT

__all__ = ["Action", "OperatorCase", "SYSTEMS", "run_case"]

SYSTEMS = {"cnn": ("cnn", False), "linear": ("linear", True), "linear_unmod": ("linear_unmod", False)}
"""system -> (loop config suffix: rtc/configs/<sim>_<suffix>.toml, modulated pyramid)."""

# the loop waits as long as the simulator takes (a loaded machine), and a frame-less wait never trips it
LOCKSTEP_SETS = ("controller.loop_on_at_start=true", "input.trigger_timeout_s=60", "safety.trip_on_timeout=false")


@dataclass(frozen=True)
class Action:
    """A control request sent once the daemon has run ``frame`` frames: ``what`` in gains (optimise on the POL
    ring), predictor (fit, then on), shadow (load ``arg``: a model path), handover (``arg``: "bumpless" or
    "plain"), stats (the stage statistics), watch (the last hand-over's measured DM steps); kept under
    ``label``."""

    frame: int
    what: str
    arg: str = ""
    label: str = ""


@dataclass(frozen=True)
class OperatorCase:
    """One run: a system, seed and bench conditions, the loop keys set and the requests sent."""

    group: str
    system: str
    variant: str
    seed: int
    magnitude: float
    gain: float
    ncpa_nm: float = 0.0
    dm_shift: float = 0.0
    wind_m_s: float = 0.0            # every layer's speed (0: the config's profile)
    loop_sets: tuple[str, ...] = ()
    actions: tuple[Action, ...] = ()
    push_pull: int = 0               # also measure the optical gains by push-pull at the run's working point, on
                                     # this many residual maps (0: not)

    @property
    def key(self) -> str:
        """A file name that says the case."""
        bench = f"m{self.magnitude:g}_g{self.gain:g}_ncpa{self.ncpa_nm:g}_shift{self.dm_shift:g}_w{self.wind_m_s:g}"
        return f"{self.group}_{self.system}_{self.variant}_{bench}_s{self.seed}"

    def sim_sets(self, n_layers: int) -> list[str]:
        """The simulator's ``--set`` keys of this case's bench."""
        sets = []
        if self.ncpa_nm:
            sets.append(f"science.ncpa_nm={self.ncpa_nm!r}")
        if self.dm_shift:
            sets.append(f"misregistration.dm_shift_act=[{self.dm_shift!r}, 0.0]")
        if self.wind_m_s:
            sets.append(f"atmosphere.wind_speeds_m_s=[{', '.join([repr(float(self.wind_m_s))] * n_layers)}]")
        return sets


@dataclass
class _Run:
    """What one run gathered from the daemon."""

    replies: dict = field(default_factory=dict)
    final: dict = field(default_factory=dict)
    zeropoint: np.ndarray | None = None
    gain_factors: np.ndarray | None = None


def _bench(sim: str, case: OperatorCase):
    """The case's bench (the simulator's config with the case's keys) and its modal basis: the zeropoint and the
    push-pull work on it."""
    from conftree import parse_overrides
    from sim_hw import build_bench, load_sim_config

    base = load_sim_config(sim)
    cfg = load_sim_config(sim, {**parse_overrides(case.sim_sets(len(base.atmosphere.wind_speeds_m_s))),
                                "photons": {"magnitude": case.magnitude}})
    return build_bench(cfg, case.seed)


def _wait_up(client, procs: dict, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        for name, p in procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with code {p.returncode} before the loop ran (see its log)")
        try:
            client.ping()
            return
        except Exception:  # not up yet: its socket is not bound
            if time.monotonic() > deadline:
                raise TimeoutError(f"the daemon did not answer within {timeout:g} s") from None
            time.sleep(0.1)


def _act(client, action: Action) -> dict:
    if action.what == "gains":
        return client.gains_optimise(None)
    if action.what == "predictor":
        fit = client.predictor("fit")
        on = client.predictor("on")
        return {"summary": fit["summary"], "driven": on["driven"]}
    if action.what == "shadow":
        return client.shadow("load", action.arg)
    if action.what == "handover":
        return client.handover(action.arg == "bumpless")
    if action.what == "stats":
        return client.stats()
    if action.what == "watch":
        return (client.shadow("status")["shadow"] or {}).get("last_handover") or {}
    raise ValueError(f"unknown action {action.what!r}")


def run_case(case: OperatorCase, *, sim: str, frames: int, settle: int, logdir: Path,
             timeout_s: float = 900.0) -> dict[str, Any]:
    """Run ``case`` and return its row (the simulator's summary, the conditions and what the requests answered).

    Raises
    ------
    RuntimeError, TimeoutError
        A process exited early or the run did not end in time (its logs in ``logdir``).
    """
    from rtc.client import CommandRefused, LoopClient

    suffix, modulated = SYSTEMS[case.system]
    shm = private_shm_dir("rtc-operator-")
    env = {**os.environ, "MILK_SHM_DIR": str(shm), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    endpoint = f"ipc://{shm}/ctl"
    summary = shm / "summary.json"
    bench = _bench(sim, case)
    loop_sets = [*LOCKSTEP_SETS, f"controller.gain={case.gain!r}", *case.loop_sets]
    if bench.ncpa_opd_nm is not None:
        from rtc.daemon.loop.dm_channels import load_m2c
        from rtc.daemon.process.config import load_loop_config, resolve_path

        cfg = load_loop_config(CONFIGS_DIR / f"{sim}_{suffix}.toml")
        n = int(load_m2c(resolve_path(cfg, cfg.dm.m2c)).shape[1])
        factors = shm / "ncpa_zeropoint.npz"
        np.savez(factors, zeropoint=-bench.modes.project(bench.ncpa_opd_nm)[:n].astype(np.float32))
        loop_sets.append(f'controller.factors="{factors}"')
    sim_args = ["sim", sim, "--clock", "lockstep", "--seed", str(case.seed), "--frames", str(frames),
                "--settle", str(settle), "--summary", str(summary), "--wait-reader", "300",
                "--magnitude", repr(case.magnitude), "--modulated" if modulated else "--unmodulated", "--no-truth"]
    for s in case.sim_sets(len(bench.cfg.atmosphere.wind_speeds_m_s)):
        sim_args += ["--set", s]
    run_args = ["run", str(CONFIGS_DIR / f"{sim}_{suffix}.toml"), "--endpoint", endpoint, "--telemetry", ""]
    for s in loop_sets:
        run_args += ["--set", s]
    logdir.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    got = _Run()
    client = None
    try:
        for name, args in (("sim", sim_args), ("daemon", run_args)):
            with open(logdir / f"{case.key}.{name}.log", "w") as log:
                procs[name] = subprocess.Popen(python_rtc(*args), env=env, stdout=log, stderr=subprocess.STDOUT,
                                               cwd=SOURCE_ROOT)
        client = LoopClient(endpoint, telemetry="", timeout=30.0, swap_timeout=120.0)
        _wait_up(client, procs, 120.0)
        todo = sorted(case.actions, key=lambda a: a.frame)
        deadline = time.monotonic() + timeout_s
        while procs["sim"].poll() is None:
            if procs["daemon"].poll() is not None:
                raise RuntimeError(f"the daemon exited with code {procs['daemon'].returncode} mid-run (see its log)")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{case.key}: not done within {timeout_s:g} s")
            done = client.status()["frames"]
            while todo and done >= todo[0].frame:
                a = todo.pop(0)
                at = int(client.status()["frames"])
                try:
                    got.replies[a.label or a.what] = {"at_frame": at, **_act(client, a)}
                except CommandRefused as exc:  # a refusal is a result (a hand-over the shadow cannot support)
                    got.replies[a.label or a.what] = {"at_frame": at, "refused": exc.error}
            time.sleep(0.02)
        if procs["sim"].returncode != 0:
            raise RuntimeError(f"rtc sim exited with code {procs['sim'].returncode} (see its log)")
        got.final = client.status()
        got.final["og_state"] = client.og("status")["og"]
        got.zeropoint = np.asarray(client.get("zeropoint"), np.float64)
        got.gain_factors = np.asarray(client.get("gain_factors"), np.float64)
    finally:
        if client is not None:
            client.close()
        for name in ("daemon", "sim"):
            if name in procs:
                stop_process(procs[name])
    row = {**asdict(case), "key": case.key, "frames": frames, **json.loads(summary.read_text())}
    row.pop("actions"), row.pop("loop_sets")
    row.update(_tools_row(got))
    if case.push_pull:
        row.update(_push_pull(case, sim, bench, modulated, got))
    shutil.rmtree(shm, ignore_errors=True)
    return row


def _tools_row(got: _Run) -> dict[str, Any]:
    """The tools' numbers of a run: tracked optical gains, the gains and predictor replies, latency, hand-over."""
    f = got.final
    out: dict[str, Any] = {"trips": f.get("trips", 0), "last_trip": f.get("last_trip", ""),
                           "missed_frames": f.get("missed_frames", 0)}
    og = f.get("og_state")
    if og and og.get("windows"):
        g = np.asarray(og["optical_gains"], np.float64)
        out.update(og_windows=int(og["windows"]), og_mean=round(float(g.mean()), 4),
                   og_gains=[round(float(v), 4) for v in g], og_recommend_open=bool(og.get("recommend_open")))
    r = got.replies
    refused = {k: v["refused"] for k, v in r.items() if "refused" in v}
    if refused:
        out["refused"] = refused
    if "gains" in r and "refused" not in r["gains"]:
        out.update(gains_at_frame=r["gains"]["at_frame"], expected_residual_nm=r["gains"]["expected_residual_nm"],
                   expected_residual_old_nm=r["gains"]["expected_residual_old_nm"])
    if "predictor" in r and "refused" not in r["predictor"]:
        s = r["predictor"]["summary"]
        out.update(predictor_at_frame=r["predictor"]["at_frame"], predictor_driven=int(r["predictor"]["driven"]),
                   held_out_with_predictor_nm=s["err_with_predictor_nm"],
                   held_out_integrator_nm=s["err_integrator_nm"])
    for label in ("stats_off", "stats_on"):
        if label in r:
            total = r[label]["stages"]["total"]
            out[f"latency_{label[6:]}_median_us"] = round(total["median_us"], 2)
            out[f"latency_{label[6:]}_p99_us"] = round(total["p99_us"], 2)
    sh = f.get("shadow")
    if sh:
        out.update(shadow_runs=sh.get("runs", 0), shadow_skipped=sh.get("skipped", 0),
                   shadow_cost_us=round(float(sh.get("cost_us", 0.0)), 2))
    watched = {"handover_1": r.get("watch_1"), "handover_2": (sh or {}).get("last_handover")}
    for label in ("handover_1", "handover_2"):
        if label in r:
            h, w = r[label], watched[label] or {}
            if "refused" in h:
                out[f"{label}_refused"] = h["refused"]
                continue
            out.update({f"{label}_{k}": h.get(k) for k in ("predicted_step_um", "plain_step_um", "switched")})
            out.update({f"{label}_{k}": w.get(k) for k in ("switch_step_um", "first_step_um", "max_step_um",
                                                           "typical_step_um", "from", "to")})
    return out


def _push_pull(case: OperatorCase, sim: str, bench, modulated: bool, got: _Run) -> dict[str, Any]:
    """The optical gains by push-pull (:mod:`rtc.offline.optical_gain`) at the working point of the run: the same
    reconstructor, gain, and final zeropoint and gain factors (the tracker's compensation), in this process;
    against the tracked ones."""
    from rtc.offline.closed_loop import load_system
    from rtc.offline.loopsim import engine_reconstructor
    from rtc.offline.optical_gain import estimate, working_point_maps

    system = {"cnn": "cnn-unmod", "linear": "linear-mod", "linear_unmod": "linear-unmod"}[case.system]
    engine = load_system(system, sim, str(MODELS_DIR))
    rec = engine_reconstructor(engine)
    n = engine.n_modes
    maps = working_point_maps(bench, modulated, rec, n, gain=case.gain, zeropoint=got.zeropoint.astype(np.float32),
                              n_maps=int(case.push_pull), gain_factors=got.gain_factors.astype(np.float32))
    if not len(maps):
        return {"push_pull_failed": True}
    pp = estimate(bench, modulated, rec, n, maps).gains
    out = {"push_pull_og_mean": round(float(np.mean(pp)), 4), "push_pull_og": [round(float(v), 4) for v in pp],
           "push_pull_maps": int(len(maps))}
    og = (got.final.get("og_state") or {}).get("optical_gains")
    if og is not None:
        d = np.asarray(og, np.float64) - pp
        out["og_tracked_minus_push_pull_rms"] = round(float(np.sqrt(np.mean(d ** 2))), 4)
    return out
