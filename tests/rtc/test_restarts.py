"""Stream ownership across restarts: the simulator, the daemon and the recorder, started in a seeded random order,
are killed with SIGKILL at seeded random moments (one, two or all of them; or stopped cleanly) and restarted in
each order, leaving every stream file, semaphore slot and write flag where the dead process left them (or
deleting the files, also under running processes). The
loop must come back every time: camera frames and DM updates resume, ``rtc ctl loop on`` closes it again and the
true residual falls, and no process exits on its own or non-zero at the end.

Each case prints one ``restart-matrix`` line (case, recovered, error) for the closing note (``pytest -s``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from rtc.paths import CONFIGS_DIR

from ._loopprocs import LoopProcs, recorded_frames

pytestmark = pytest.mark.slow

CONFIG = CONFIGS_DIR / "small_cnn.toml"
# As shipped, but a 2 s trigger timeout: a loaded test machine may stall the lockstep pair for longer than the
# shipped 0.5 s, which would open the loop (correctly) and blur what is tested here.
SETS = ("input.trigger_timeout_s=2.0",)
RECORDED = ("camwfs", "aol0_modeval", "dm00disp01")


@dataclass(frozen=True)
class Case:
    name: str
    stop: tuple[str, ...]      # processes killed (or stopped), in this order
    restart: tuple[str, ...]   # and started again, in this order
    signal: str = "kill"       # 'kill': SIGKILL; 'term': clean stop (files left behind)
    early: bool = False        # kill during the process's start-up instead of while the loop runs
    remove: tuple[str, ...] = ()  # stream files deleted after the stop (or while everything runs)

    def __str__(self) -> str:
        return self.name


CASES = [
    Case("sim", ("sim",), ("sim",)),
    Case("daemon", ("daemon",), ("daemon",)),
    Case("recorder", ("recorder",), ("recorder",)),
    Case("sim+daemon/daemon-first", ("sim", "daemon"), ("daemon", "sim")),
    Case("daemon+sim/sim-first", ("daemon", "sim"), ("sim", "daemon")),
    Case("all/recorder-daemon-sim", ("sim", "recorder", "daemon"), ("recorder", "daemon", "sim")),
    Case("all/sim-daemon-recorder", ("daemon", "sim", "recorder"), ("sim", "daemon", "recorder")),
    Case("all-stopped/daemon-sim-recorder", ("recorder", "daemon", "sim"), ("daemon", "sim", "recorder"), "term"),
    Case("daemon-in-startup", ("daemon",), ("daemon",), early=True),
    Case("sim-in-startup", ("sim",), ("sim",), early=True),
    Case("sim+its-files-removed", ("sim",), ("sim",), remove=("camwfs", "camsci", "simtruth", "dm00disp")),
    Case("camera-file-removed-live", (), (), remove=("camwfs",)),
    Case("dm-file-removed-live", (), (), remove=("dm00disp",)),
]


class _Run:
    def __init__(self, procs: LoopProcs, tmp, rng) -> None:
        self.procs, self.tmp, self.rng = procs, tmp, rng
        self.sessions = []

    def start(self, role: str) -> None:
        p = self.procs
        if role == "sim":
            p.start_sim()
        elif role == "daemon":
            p.start_daemon(CONFIG, *SETS)
        else:
            session = self.tmp / f"session{len(self.sessions)}"
            self.sessions.append(session)
            p.start_recorder(session, *RECORDED)

    def running(self, frames: int, what: str, closes: bool = True) -> None:
        """Frames and DM updates flow; with ``closes``, the loop closes and the residual falls; nothing died."""
        p = self.procs
        p.wait_daemon()
        moved = p.advancing(("camwfs", "dm00disp", "dm00disp01"), frames, 90)
        assert min(moved.values()) >= frames, f"{what}: streams moved {moved}, dead {p.dead()}\n{p.logs()}"
        if not closes:
            return
        open_nm, closed_nm, status = p.open_and_closed_residual(open_frames=20, closed_frames=150)
        assert status["loop"] is True, f"{what}: loop not closed: {status}\n{p.logs()}"
        assert closed_nm < 0.5 * open_nm, (f"{what}: residual {open_nm:.0f} nm open, {closed_nm:.0f} nm closed"
                                           f"\n{p.logs()}")
        assert not p.dead(), f"{what}: exited on their own: {p.dead()}\n{p.logs()}"


# Episodes run one after the other on the same processes (what an engineer does on a bench, and one start-up
# per chain instead of one per case); a chain stops at its first failure.
CHAINS = {
    "A": ["sim", "daemon", "recorder", "sim+daemon/daemon-first", "camera-file-removed-live"],
    "B": ["daemon+sim/sim-first", "all/recorder-daemon-sim", "daemon-in-startup", "sim+its-files-removed"],
    "C": ["all/sim-daemon-recorder", "all-stopped/daemon-sim-recorder", "sim-in-startup", "dm-file-removed-live"],
}
_BY_NAME = {c.name: c for c in CASES}


def test_every_case_is_in_a_chain():
    assert sorted(n for chain in CHAINS.values() for n in chain) == sorted(_BY_NAME)


def _episode(case: Case, run: _Run, rng) -> None:
    procs = run.procs
    if case.early:  # restart it, then kill it while it starts up (before or just after its first frame)
        for role in case.stop:
            assert procs.stop(role) == 0, f"{role} did not stop cleanly\n{procs.logs()}"
            run.start(role)
            time.sleep(float(rng.uniform(0.2, 2.0)))
    else:
        time.sleep(float(rng.uniform(0.05, 1.5)))  # a random moment of the running loop
    for role in case.stop:
        if case.signal == "kill":
            procs.kill(role)
        else:
            assert procs.stop(role) == 0, f"{role} did not stop cleanly\n{procs.logs()}"
        time.sleep(float(rng.uniform(0.0, 0.3)))
    for name in case.remove:
        (procs.shm / f"{name}.im.shm").unlink(missing_ok=True)
    for role in case.restart:
        run.start(role)
        time.sleep(float(rng.uniform(0.0, 0.5)))
    run.running(50, f"{case.name}: after the restart")


@pytest.mark.parametrize("chain", sorted(CHAINS))
def test_the_loop_recovers_from_any_kill_and_restart_order(chain, shm, tmp_path, ipc_dir):
    rng = np.random.default_rng(1000 + ord(chain))
    procs = LoopProcs(shm, ipc_dir, tmp_path)
    run = _Run(procs, tmp_path, rng)
    results: list[tuple[str, str, float]] = []
    try:
        t0 = time.monotonic()
        order = [str(r) for r in rng.permutation(["sim", "daemon", "recorder"])]  # any start order
        try:
            for role in order:
                run.start(role)
                time.sleep(float(rng.uniform(0.0, 0.3)))
            run.running(30, "first start", closes=False)
        finally:
            results.append((f"start {'-'.join(order)}", "", time.monotonic() - t0))
        for name in CHAINS[chain]:
            t0 = time.monotonic()
            try:
                _episode(_BY_NAME[name], run, rng)
            except AssertionError as exc:
                results.append((name, str(exc).splitlines()[0], time.monotonic() - t0))
                raise
            results.append((name, "", time.monotonic() - t0))
        codes = procs.stop_all()
        assert set(codes.values()) == {0}, f"exit codes at the end {codes}\n{procs.logs()}"
        last = recorded_frames(run.sessions[-1])
        assert last.get("camwfs", 0) > 0, f"the last recorder session wrote {last}\n{procs.logs()}"
    finally:
        procs.stop_all()
        for name, error, dt in results:
            print(f"\nrestart-matrix | {chain} | {name} | recovered {'no' if error else 'yes'} | {error or '-'} | "
                  f"{dt:.1f} s", end="")
        print()
