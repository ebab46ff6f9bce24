"""Resumable, parallel sweeps: one JSON record per run in ``OUT/runs/KEY.json``, runs already there are kept.

Where it sits: the runner of ``rtc eval closed-loop`` (:mod:`rtc.offline.closed_loop`) and ``rtc eval robustness``
(:mod:`rtc.offline.robustness`). A spec is any object with a ``key`` (the run's file name); ``run_one(spec, cfg)``
returns its JSON-able record. Each record is written to a temporary file and renamed, so a killed sweep leaves no
half-written record for the resume to trust.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path
from typing import Any, Callable, Sequence

from rtc.offline.progress import Progress

__all__ = ["run_missing"]


def _run(job: tuple[Callable[[Any, Any], dict], Any, Any, str]) -> str:
    run_one, spec, cfg, out = job
    path = Path(out) / "runs" / f"{spec.key}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(run_one(spec, cfg)))
    tmp.replace(path)
    return spec.key


def run_missing(specs: Sequence[Any], run_one: Callable[[Any, Any], dict], cfg: Any, out: str | Path, label: str,
                *, workers: int = 2, progress: bool = True) -> dict[str, dict]:
    """Run every spec without a record in ``out/runs`` (``workers`` spawned processes; ``run_one`` must be a
    module-level function), then return ``{key: record}`` for all ``specs``."""
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    todo = [(run_one, s, cfg, str(out)) for s in specs if not (out / "runs" / f"{s.key}.json").exists()]
    bar = Progress(len(specs), label, "runs", enabled=progress)
    bar.resume(len(specs) - len(todo))
    if workers > 1 and len(todo) > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            for _ in pool.imap_unordered(_run, todo):
                bar.update(1)
    else:
        for job in todo:
            _run(job)
            bar.update(1)
    bar.close()
    return {s.key: json.loads((out / "runs" / f"{s.key}.json").read_text()) for s in specs}
