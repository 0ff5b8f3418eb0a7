"""LIGGGHTS under ``mpirun``: every rank runs the library, rank 0 drives the input and gathers the particles.

    mpirun -np K .venv/bin/reftri liggghts INPUT ...

Every rank opens LIGGGHTS on ``MPI.COMM_WORLD`` (mpi4py; ``lammps_open`` with its communicator). Rank 0 reads
the input (`reftri.sim.liggghts_input.InputDriver`) and calls the library through an `MpiSession`, which
broadcasts each call (name and arguments) before making it itself; the other ranks (`follow`) receive the
calls and make them too, so every rank executes the same LIGGGHTS commands in the same order, as LIGGGHTS
requires, and collective evaluations (equal-style variables, computes with reductions) match up.

Gathering a frame (`MpiSession.snapshot`): each rank packs its local particles (``extract_atom`` of id, x, v,
radius, image flags and the per-atom contact-count compute: `Liggghts.local_state`) into one (10, n) float64
array and rank 0 receives them with one ``MPI_Gatherv``; `unpack_state` orders them by id. ``lammps_gather_atoms`` was measured
against it (benchmarks/liggghts_gather.py): it needs consecutive ids 1..N (no deleted or inserted particles),
gathers one field per call, reaches only atom fields (not a compute), and sums an N-row buffer over all ranks
with ``MPI_Allreduce``, so every rank allocates and receives the whole system.

CPU accounting (`MpiSession.cpu_accounts`): every rank counts the CPU time of its main thread
(``time.thread_time``) spent in LIGGGHTS ``run`` commands (``run``), in snapshots (``snapshot``: packing the
local particles, the Gatherv, on rank 0 the unpacking) and in all (``total``, since the session opened; on a
follower the rest is mostly waiting for rank 0's next call, which Open MPI does spinning), so that the
hook's cost can be set against LIGGGHTS' own (benchmarks/paper_scale.py).
"""
from __future__ import annotations

import os
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from reftri.sim.liggghts_lib import STATE_COLUMNS, Liggghts, LiggghtsError

__all__ = ["launched_by_mpirun", "world", "MpiSession", "follow", "CpuAccount"]

#: environment variables set by Open MPI, MPICH/Hydra or a PMIx launcher (srun --mpi=pmix) in each rank
_LAUNCHER_VARIABLES = ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK", "PMI_RANK", "MPI_LOCALNRANKS")


def launched_by_mpirun() -> bool:
    """Whether this process is a rank started by an MPI launcher (mpirun, mpiexec, srun with PMI)."""
    return any(v in os.environ for v in _LAUNCHER_VARIABLES)


def world() -> Any:
    """``MPI.COMM_WORLD`` (importing mpi4py initializes MPI)."""
    try:
        from mpi4py import MPI
    except ImportError as exc:
        raise LiggghtsError("mpirun needs mpi4py (Debian: apt-get install python3-mpi4py; the virtual "
                            f"environment must see the system packages): {exc}") from None
    return MPI.COMM_WORLD


class CpuAccount:
    """CPU seconds of this rank's main thread: in ``run`` commands, in snapshots, and in all since creation."""

    def __init__(self) -> None:
        self.t0 = time.thread_time()
        self.run = 0.0
        self.snapshot = 0.0

    @staticmethod
    def is_run(name: str, args: Sequence[Any]) -> bool:
        return name == "command" and bool(args) and str(args[0]).split(None, 1)[:1] == ["run"]

    def as_dict(self) -> Dict[str, float]:
        return {"run": self.run, "snapshot": self.snapshot, "total": time.thread_time() - self.t0}


class MpiSession:
    """Rank 0's view of LIGGGHTS on all ranks: every method of `Liggghts` is broadcast, then called here.

    `gather_state` collects the particles of all ranks on rank 0. `close` ends the followers' loop too.
    """

    def __init__(self, lig: Liggghts, comm: Any):
        self.lig = lig
        self.comm = comm
        self.size = int(comm.Get_size())
        self.screen, self.log = lig.screen, lig.log
        self._closed = False
        self.cpu = CpuAccount()

    def _call(self, name: str, *args: Any, **kw: Any) -> Any:
        self.comm.bcast((name, args, kw), root=0)
        if not CpuAccount.is_run(name, args):
            return getattr(self.lig, name)(*args, **kw)
        t0 = time.thread_time()
        try:
            return getattr(self.lig, name)(*args, **kw)
        finally:
            self.cpu.run += time.thread_time() - t0

    def cpu_accounts(self) -> List[Dict[str, float]]:
        """Every rank's `CpuAccount` (rank 0 first): one collective call."""
        self.comm.bcast(("cpu_accounts", (), {}), root=0)
        return self.comm.gather(self.cpu.as_dict(), root=0)

    def __getattr__(self, name: str) -> Callable[..., Any]:
        if name.startswith("_") or not callable(getattr(Liggghts, name, None)):
            raise AttributeError(name)
        return lambda *a, **k: self._call(name, *a, **k)

    def gather_state(self, coordination_compute: Optional[str] = None) -> np.ndarray:
        """All particles as a (10, N) `STATE_COLUMNS` array on rank 0 (one MPI_Gatherv)."""
        self.comm.bcast(("gather_state", (coordination_compute,), {}), root=0)
        return _gather(self.lig, self.comm, coordination_compute)

    def snapshot(self, coordination_compute: Optional[str] = None, computes: Sequence[str] = (),
                 variables: Sequence[str] = ()) -> Dict[str, Any]:
        """`Liggghts.snapshot` on every rank, the particles of all ranks gathered on rank 0."""
        args = (coordination_compute, tuple(computes), tuple(variables))
        self.comm.bcast(("snapshot", args, {}), root=0)
        t0 = time.thread_time()
        try:
            try:
                snap = self.lig.snapshot(*args)
            except (LiggghtsError, KeyError, ValueError, TypeError):
                _gather_columns(np.zeros((len(STATE_COLUMNS), 0)), self.comm)  # the others are gathering
                raise
            snap["state"] = _gather_columns(snap["state"], self.comm)
            return snap
        finally:
            self.cpu.snapshot += time.thread_time() - t0

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.comm.bcast(("__close__", (), {}), root=0)
        finally:
            self.lig.close()


def _gather(lig: Liggghts, comm: Any, coordination_compute: Optional[str]) -> np.ndarray:
    error = None
    try:
        local = lig.local_state(coordination_compute)
    except LiggghtsError as exc:  # every rank still takes part in the gather, then rank 0 reports
        local, error = np.zeros((len(STATE_COLUMNS), 0)), exc
    out = _gather_columns(local, comm)
    if error is not None and comm.Get_rank() == 0:
        raise error
    return out


def _gather_columns(local: np.ndarray, comm: Any) -> np.ndarray:
    """Every rank's (10, n_rank) `STATE_COLUMNS` block side by side on rank 0: (10, N), one MPI_Gatherv of
    the contiguous blocks (other ranks get their own block back)."""
    from mpi4py import MPI

    local = np.ascontiguousarray(local, dtype=np.float64)
    k = len(STATE_COLUMNS)
    counts = comm.gather(local.size, root=0)
    if comm.Get_rank() != 0:
        comm.Gatherv(local, None, root=0)
        return local
    counts = np.asarray(counts, dtype=np.int64)
    flat = np.empty(int(counts.sum()), dtype=np.float64)
    displs = np.concatenate([[0], np.cumsum(counts)[:-1]])
    comm.Gatherv(local, [flat, counts, displs, MPI.DOUBLE], root=0)
    if len(counts) == 1:
        return flat.reshape(k, -1)
    return np.concatenate([flat[d:d + c].reshape(k, -1) for d, c in zip(displs, counts)], axis=1)


def follow(lig: Liggghts, comm: Any) -> int:
    """The loop of ranks other than 0: make every call rank 0 broadcasts, until it closes the session.

    Errors are rank 0's to report (it makes the same call on the same state); a follower only keeps in
    step with it. Returns 0.
    """
    cpu = CpuAccount()
    while True:
        name, args, kw = comm.bcast(None, root=0)
        if name == "__close__":
            lig.close()
            return 0
        if name == "cpu_accounts":
            comm.gather(cpu.as_dict(), root=0)
            continue
        if name == "gather_state":
            _gather(lig, comm, *args, **kw)
            continue
        t0 = time.thread_time()
        if name == "snapshot":
            try:
                local = lig.snapshot(*args, **kw)["state"]
            except (LiggghtsError, KeyError, ValueError, TypeError):
                local = np.zeros((len(STATE_COLUMNS), 0))
            _gather_columns(local, comm)
            cpu.snapshot += time.thread_time() - t0
            continue
        try:
            getattr(lig, name)(*args, **kw)
        except (LiggghtsError, KeyError, ValueError, TypeError, OSError):
            pass
        if CpuAccount.is_run(name, args):
            cpu.run += time.thread_time() - t0


def exit_quietly_on_error_all() -> None:
    """On a follower: when LIGGGHTS ends every rank with ``error->all`` (MPI finalized, then ``exit(1)``),
    leave with status 0 at once, so that mpirun waits for rank 0, which reports the error and closes the
    run folder; rank 0's status (1) is the job's."""
    from reftri.sim.liggghts_lib import on_process_exit

    def leave(_status: int) -> None:
        try:
            sys.stderr.flush()
        finally:
            os._exit(0)

    on_process_exit(leave)
