"""Ray runner for the paper benchmark: the trials of :func:`sim.bench.run_benchmark` as Ray tasks.

``run_benchmark(out, ..., runner=RayRunner("auto"))`` (CLI: ``flightstack bench paper --ray ADDRESS``) keeps
everything else of the local run: ``results.jsonl`` is appended as each task finishes (a killed run loses only the
trials that were running), ``--resume`` skips the recorded trials and refuses changed planner options, and each
record is the one :func:`sim.bench.run_trial` returns, computed in a Ray worker process (workers keep their
planners between trials, as the local pool's processes do).

``address``: an existing cluster (``"auto"``, ``"127.0.0.1:6379"``), or ``"local"``: a Ray instance started for this
run, bound to 127.0.0.1 with the dashboard off, and shut down at the end. Each task asks for
``num_cpus = threads_per_trial`` (its torch and RDA threads). Usage statistics are switched off
(``RAY_USAGE_STATS_ENABLED=0``) for the instances this module starts. Ray is an optional extra
(``pip install 'flightstack[ray]'``); it is imported only here, and only when a run starts.

Loopback: on Linux ``ray.init`` replaces a node address of 127.0.0.1 by the machine's outward address (and its
gRPC servers then listen on every interface; a driver joining ``127.0.0.1:PORT`` dials the outward address and
hangs). For ``"local"`` and a loopback ``HOST:PORT`` this module sets Ray's single-machine switch
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (the default on macOS and Windows: the node address is 127.0.0.1 and every
server binds to it) for the run, and refuses to run if the node address is not 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from sim.bench import BenchError, died_record, run_trial_kw

logger = logging.getLogger(__name__)

__all__ = ["LOCAL", "RayRunner", "import_ray"]

#: ``address`` value that starts a local instance (127.0.0.1, no dashboard) for the run.
LOCAL = "local"
INSTALL_HINT = "pip install 'flightstack[ray]'"
_POLL_S = 1.0  # ray.wait timeout: the loop stays responsive to Ctrl-C
LOOPBACK = "127.0.0.1"
_CONNECT_TIMEOUT_S = 5.0
_LOCAL_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def import_ray() -> ModuleType:
    """The ``ray`` module, or a :class:`~sim.bench.BenchError` naming the extra to install."""
    try:
        import ray
    except ImportError as exc:
        raise BenchError(
            f"--ray: Ray is not installed ({exc}); install the optional extra with: {INSTALL_HINT}"
        ) from None
    return ray


@dataclass(frozen=True)
class RayRunner:
    """Runs benchmark trials as Ray tasks (see the module docstring).

    Attributes:
        address: ``"local"``, ``"auto"`` or ``"HOST:PORT"`` of a running cluster's head.
        threads_per_trial: CPUs per task (``num_cpus``) and the trial's torch/RDA threads.
        num_cpus: CPUs of the local instance (``address="local"`` only; default: this machine's cores).
    """

    address: str
    threads_per_trial: int = 1
    num_cpus: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.address, str) or not self.address.strip():
            raise BenchError(f"--ray: {self.address!r}, expected 'local', 'auto' or HOST:PORT of a Ray cluster")
        if not (isinstance(self.threads_per_trial, int) and self.threads_per_trial >= 1):
            raise BenchError(f"--threads-per-trial: {self.threads_per_trial!r}, expected an int >= 1")
        _host_port(self.address)  # a malformed HOST:PORT fails here
        if self.num_cpus is not None:
            if self.address != LOCAL:
                raise BenchError(
                    f"num_cpus: {self.num_cpus!r} is for --ray local only, not for the cluster at "
                    f"{self.address!r} (its nodes bring their own CPUs)"
                )
            if not (isinstance(self.num_cpus, int) and self.num_cpus >= self.threads_per_trial):
                raise BenchError(
                    f"num_cpus: {self.num_cpus!r}, expected an int >= threads_per_trial ({self.threads_per_trial})"
                )
        import_ray()  # fail before the run folder is touched

    def record(self) -> dict[str, Any]:
        """This runner's settings for ``run.json``."""
        return {
            "kind": "ray",
            "address": self.address,
            "num_cpus_per_task": self.threads_per_trial,
            "local_num_cpus": self.local_cpus() if self.address == LOCAL else None,
        }

    def local_cpus(self) -> int:
        return self.num_cpus if self.num_cpus is not None else max(self.threads_per_trial, os.cpu_count() or 1)

    def _connect(self, ray: ModuleType) -> bool:
        """Start or join Ray; True when this call did (and so must shut it down)."""
        if ray.is_initialized():
            logger.info("bench: Ray already initialised in this process; using it")
            return False
        if self.address == LOCAL:
            ray.init(
                address="local",  # always a new instance, never one that RAY_ADDRESS or /tmp/ray points at
                num_cpus=self.local_cpus(),
                include_dashboard=False,
                _node_ip_address=LOOPBACK,
                log_to_driver=False,
                configure_logging=False,
            )
        else:
            hp = _host_port(self.address)
            if hp is not None:  # ray.init retries an address that does not answer for minutes
                try:
                    socket.create_connection(hp, timeout=_CONNECT_TIMEOUT_S).close()
                except OSError as exc:
                    raise BenchError(
                        f"--ray: nothing answers at {self.address} ({exc}); expected a running Ray cluster's head "
                        "(ray start --head) or 'local'"
                    ) from None
            ray.init(address=self.address, log_to_driver=False, configure_logging=False)
        ip = ray.util.get_node_ip_address()
        if self.loopback and ip != LOOPBACK:
            ray.shutdown()
            raise BenchError(
                f"--ray {self.address}: the Ray node address is {ip}, expected {LOOPBACK} (loopback only); "
                "this Ray version ignores RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0"
            )
        return True

    @property
    def loopback(self) -> bool:
        """True for ``local`` and for a cluster address on a loopback host: everything stays on 127.0.0.1."""
        hp = _host_port(self.address)
        return self.address == LOCAL or (hp is not None and _is_loopback_host(hp[0]))

    def run(self, jobs: Sequence[dict[str, Any]], finish: Callable[[dict[str, Any]], None]) -> None:
        """Run :func:`sim.bench.run_trial` with each of ``jobs`` (its keyword arguments) as a Ray task and call
        ``finish`` with each record as it arrives (a task that dies becomes an ``outcome = "error"`` record)."""
        if not jobs:
            return
        with _local_env(self.loopback):
            self._run(import_ray(), jobs, finish)

    def _run(self, ray: ModuleType, jobs: Sequence[dict[str, Any]], finish: Callable[[dict[str, Any]], None]) -> None:
        started = self._connect(ray)
        pending: dict[Any, dict[str, Any]] = {}
        try:
            cpus = float(ray.cluster_resources().get("CPU", 0.0))
            if cpus < self.threads_per_trial:
                raise BenchError(
                    f"--threads-per-trial: {self.threads_per_trial}, but the Ray cluster at "
                    f"{self.address!r} has {cpus:g} CPUs; no trial could be scheduled"
                )
            slots = int(cpus // self.threads_per_trial)
            logger.info(
                "bench: Ray at %s: %g CPUs, %d per trial, up to %d trials at once",
                self.address,
                cpus,
                self.threads_per_trial,
                slots,
            )
            if slots > 1 and any(float(kw.get("compute_scale", 0.0)) > 0 for kw in jobs):
                logger.warning(
                    "bench: up to %d parallel Ray trials share the nodes' CPUs, which inflates the "
                    "measured compute latency",
                    slots,
                )
            task = ray.remote(run_trial_kw).options(num_cpus=self.threads_per_trial, max_retries=1)
            pending = {task.remote(kw): kw for kw in jobs}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=_POLL_S)
                for ref in ready:
                    kw = pending.pop(ref)
                    try:
                        rec = ray.get(ref)
                    except Exception as exc:  # the worker died (killed, out of memory) or the node was lost
                        logger.error("bench: Ray task for %s seed %d died: %s", kw["method"], kw["seed"], exc)
                        rec = died_record(kw, exc)
                    finish(rec)
        finally:
            # Interrupted (Ctrl-C, SIGTERM): the driver's exit ends its job's tasks. No ray.cancel(force=True) here:
            # with Ray 2.61 it aborted the driver at a SIGTERM and left a local instance's agents running.
            if pending:
                logger.warning("bench: %d Ray trials not finished; they end with this driver", len(pending))
            if started:
                ray.shutdown()


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``HOST:PORT`` address; None for ``local``, ``auto`` and ``scheme://`` addresses."""
    if address in (LOCAL, "auto") or "://" in address:
        return None
    host, sep, port = address.rpartition(":")
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise BenchError(f"--ray: {address!r}, expected 'local', 'auto' or HOST:PORT of a Ray cluster's head")
    return host.strip("[]"), int(port)


def _is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name
        return False


@contextlib.contextmanager
def _local_env(local: bool) -> Iterator[None]:
    """For a loopback run: Ray's single-machine mode (node address 127.0.0.1) and no usage statistics, in this
    process and the Ray processes it starts; restored afterwards."""
    if not local:
        yield
        return
    saved = {k: os.environ.get(k) for k in _LOCAL_ENV}
    os.environ.update(_LOCAL_ENV)
    consts = _ray_constants()
    flag = getattr(consts, "ENABLE_RAY_CLUSTER", None)
    if flag is not None:  # ray already imported: its constant was read at import
        consts.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if flag is not None:
            consts.ENABLE_RAY_CLUSTER = flag


def _ray_constants() -> Any:
    try:
        from ray._private import ray_constants
    except ImportError:  # pragma: no cover - a Ray without the module: the node address check still guards
        return None
    return ray_constants
