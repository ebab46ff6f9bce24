"""Distributed training for ``rtc train`` under torchrun: process-group set-up, rank shares, collectives.

Where it sits: :mod:`rtc.cli.train` calls :func:`init` once (torchrun's ``WORLD_SIZE``/``RANK``/``LOCAL_RANK``
environment) and hands the :class:`DistContext` to :func:`rtc.offline.train.run_training` and
:func:`engines.training.train`. Without ``WORLD_SIZE`` (or with 1) no process group is created and every
collective below is a no-op, so a plain ``rtc train`` never touches ``torch.distributed``.

Backends: NCCL when the training device is a GPU (one GPU per process, ``cuda:LOCAL_RANK``), gloo on CPU.
Sharding rule (:func:`share`): ``n`` items split into ``world`` contiguous blocks whose sizes differ by at most
one (the first ``n % world`` blocks are one longer), the layout of ``numpy.array_split``.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Sequence

import torch

__all__ = ["DistContext", "SINGLE", "init", "resolve_device", "share", "shutdown", "exit_rank", "state_sha256"]


def share(n: int, rank: int, world: int) -> tuple[int, int]:
    """``[lo, hi)`` of rank ``rank``'s block when ``n`` items are split over ``world`` ranks."""
    base, extra = divmod(int(n), int(world))
    lo = rank * base + min(rank, extra)
    return lo, lo + base + (1 if rank < extra else 0)


def resolve_device(kind: str, local_rank: int = 0) -> torch.device:
    """``"cpu"``, ``"cuda"`` (this process's GPU, ``cuda:LOCAL_RANK``; an error without one) or ``"auto"``."""
    if kind not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {kind!r}")
    if kind == "cpu" or (kind == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError("train.device = 'cuda' but torch sees no GPU (torch.cuda.is_available() is False)")
    n = torch.cuda.device_count()
    if local_rank >= n:
        raise RuntimeError(f"LOCAL_RANK {local_rank} but only {n} GPU(s) on this node; run at most {n} "
                           "processes per node (torchrun --nproc-per-node)")
    return torch.device("cuda", local_rank)


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job; ``backend`` None = single process, no process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that calibrates, writes checkpoints, the export and the summary, and prints."""
        return self.rank == 0

    def _device(self) -> torch.device:
        return torch.device("cuda", self.local_rank) if self.backend == "nccl" else torch.device("cpu")

    def barrier(self) -> None:
        """Wait until every rank gets here."""
        if self.enabled:
            import torch.distributed as dist

            dist.barrier(device_ids=[self.local_rank] if self.backend == "nccl" else None)

    def broadcast(self, obj: Any, src: int = 0) -> Any:
        """Rank ``src``'s ``obj`` on every rank (picklable objects)."""
        if not self.enabled:
            return obj
        import torch.distributed as dist

        box = [obj if self.rank == src else None]
        dist.broadcast_object_list(box, src=src, device=self._device())
        return box[0]

    def gather(self, obj: Any) -> list:
        """Every rank's ``obj``, in rank order, on every rank."""
        if not self.enabled:
            return [obj]
        import torch.distributed as dist

        out: list = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def sum(self, values: Sequence[float]) -> list[float]:
        """Element-wise sum over ranks, in float64."""
        if not self.enabled:
            return [float(v) for v in values]
        import torch.distributed as dist

        t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=self._device())
        dist.all_reduce(t)
        return [float(v) for v in t.cpu()]


SINGLE = DistContext()


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment {name}={raw!r} is not an integer (set by torchrun)") from None


def init(device: str = "auto", *, backend: str = "auto", timeout_s: float = 3600.0) -> DistContext:
    """Join torchrun's process group, or return :data:`SINGLE` when not launched by it.

    Parameters
    ----------
    device : {"auto", "cpu", "cuda"}
        The training device (``train.device``); decides the backend under ``backend="auto"``.
    backend : {"auto", "gloo", "nccl"}
        ``auto``: NCCL when training on GPUs, gloo otherwise.
    timeout_s : float
        How long a rank waits at a collective (e.g. while rank 0 calibrates or a slow rank finishes its data
        chunks) before the job fails.

    Returns
    -------
    DistContext

    Raises
    ------
    ValueError or RuntimeError
        Malformed torchrun environment, no GPU for ``device="cuda"``, or a failed rendezvous.
    """
    world = _env_int("WORLD_SIZE", 1)
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    dev = resolve_device(device, local_rank)  # a bad device fails here, before hours of data generation
    if world <= 1:
        return SINGLE
    if not 0 <= rank < world:
        raise ValueError(f"RANK={rank} outside 0..WORLD_SIZE-1={world - 1}")
    if backend not in ("auto", "gloo", "nccl"):
        raise ValueError(f"backend must be 'auto', 'gloo' or 'nccl', got {backend!r}")
    if backend == "auto":
        backend = "nccl" if dev.type == "cuda" else "gloo"
    if backend == "nccl" and dev.type != "cuda":
        raise ValueError("backend 'nccl' needs train.device on a GPU ('cuda' or 'auto' with a GPU)")
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s))
    return DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank,
                       backend=backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (no-op for a single process). On success every rank calls :meth:`DistContext.barrier`
    first (the caller's job: on an error path a barrier would wait for ranks that may never come)."""
    if ctx.enabled:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def exit_rank(ctx: DistContext, code: int) -> int:
    """A torchrun rank ends here with ``os._exit`` once its work and output are done: the interpreter's own
    teardown can destroy torch's communication threads still joinable and abort the process ("terminate called
    without an active exception"), turning a finished run into a failed rank. A single process returns ``code``."""
    if not ctx.enabled:
        return code
    import logging
    import os
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


def state_sha256(module: torch.nn.Module) -> str:
    """sha256 over a module's state (names and bytes, in state_dict order): equal on every rank after DDP."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
