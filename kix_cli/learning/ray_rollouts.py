"""Ray actors as :class:`~kix_cli.learning.rollouts.Rollouts`: every collector
beyond this process (``--rollout-workers N``, ``--overlap-rollouts``).

``--rollout-workers N`` means N collectors: this process collects the first share of
the environments and N - 1 actors the others (so N collectors' worth of work runs on
N cores), :class:`RayRollouts`. With ``--overlap-rollouts`` one actor per share
collects the next batch while this process updates on the last,
:class:`OverlappedRayRollouts`. Each actor owns a share of the environments, the
skills and acting copies of the networks, built inside the actor by a *share
builder*: a module-level function (picklable by reference, so nothing of the
driver's state travels) that returns the share's ``collect_share`` and the modules it
acts with. The learner stays in the driver: every collection sends the learner's
weights that changed since the last one (frozen skills travel once) through the
object store (one ``ray.put`` of their safetensors bytes, whatever the number of
actors), every actor loads them and collects its share, and the driver merges the
shares as it would its own. A share is seeded by its place among the shares, not by
who collects it: an actor's share is, bit for bit, what this process would collect in
its place.

Without an address Ray starts on this machine's cores; ``--ray-address auto`` or
``ray://host:port`` joins a running cluster (docs/cluster.md). An actor that dies is
recreated with fresh environments (its share's seeds moved on, so it does not replay
its first episodes) and asked again; after :data:`MAX_RESTARTS` deaths in one run the
run stops with a :class:`~kix_cli.learning.rollouts.CollectorError`, which the
training loop turns into a saved checkpoint and one line. Nothing waits forever: a
share that takes longer than ``timeout_s`` counts as a dead actor.

Ray is an optional extra (``pip install -e ".[ray]"``); :func:`require_ray` says so
in one line when it is missing.

Joining a cluster is bounded in time: before ``ray.init`` the address must accept a
connection within ``$KIX_RAY_CONNECT_TIMEOUT`` seconds (default 30), else one line
names it (:func:`check_reachable`); Ray itself would retry for many minutes. And
Ray's own signal handlers, which ``ray.init`` installs (a SIGTERM then dumps a native
stack and aborts), are replaced again by the ones this process had, so SIGTERM still
stops a run as Ctrl-C does: it saves and says how to resume.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import time
from collections.abc import Callable
from typing import Any

import torch
from kix_registry.errors import UserError

from kix_cli.execution.gc_tuning import fewer_collections
from kix_cli.learning.rollouts import CollectorError, Share

INSTALL_HINT = 'pip install -e ".[ray]" (or: pip install ray)'
BACKENDS: tuple[str, ...] = ("local", "ray")
#: Actor deaths a run survives before it stops.
MAX_RESTARTS = 3
#: Seconds a share may take before its actor counts as lost.
DEFAULT_TIMEOUT_S = 1800.0
#: Environment variable: seconds to wait for a cluster's address to answer.
CONNECT_TIMEOUT_ENV = "KIX_RAY_CONNECT_TIMEOUT"
DEFAULT_CONNECT_TIMEOUT_S = 30.0

ShareBuilder = Callable[..., tuple[Callable[[], Share], dict[str, torch.nn.Module]]]


class RayUnavailableError(UserError):
    """``--backend ray`` without Ray installed, or a cluster that cannot be joined."""


def require_ray(needed_by: str = "--backend ray") -> Any:
    """The ``ray`` module, or one line saying that ``needed_by`` (the option asking
    for Ray) needs it and how to install it."""
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(f"{needed_by} needs Ray: {INSTALL_HINT}") from None
    return ray


def connect_timeout() -> float:
    """Seconds to wait for a Ray address to answer: ``$KIX_RAY_CONNECT_TIMEOUT`` or 30."""
    raw = os.environ.get(CONNECT_TIMEOUT_ENV, "").strip()
    if not raw:
        return DEFAULT_CONNECT_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise RayUnavailableError(
            f"{CONNECT_TIMEOUT_ENV} must be a number of seconds above 0, got {raw!r}"
        )
    return value


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of ``host:port`` or ``ray://host:port``; None for ``auto`` and
    anything else Ray resolves itself."""
    text = address.strip()
    if text.startswith("ray://"):
        text = text[len("ray://") :]
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float | None = None) -> None:
    """One line naming ``address`` unless it accepts a TCP connection within
    ``timeout_s`` (default :func:`connect_timeout`), retried while a head node may
    still be starting. ``auto`` is left to Ray."""
    target = _host_port(address)
    if target is None:
        return
    timeout_s = connect_timeout() if timeout_s is None else timeout_s
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection(target, timeout=max(0.1, min(left, 5.0))):
                return
        except OSError as error:
            reason = error.strerror or str(error) or type(error).__name__
        if time.monotonic() + 0.5 >= deadline:
            raise RayUnavailableError(
                f"cannot reach the Ray cluster at {address} within {timeout_s:g} s "
                f"({reason}); check --ray-address (or {CONNECT_TIMEOUT_ENV} to wait longer)"
            )
        time.sleep(0.5)


@contextlib.contextmanager
def _keep_signal_handlers() -> Any:
    """Put back the SIGTERM and SIGINT handlers ``ray.init`` replaces (main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    kept = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in kept.items():
            if handler is not None:
                signal.signal(sig, handler)


def start_ray(address: str | None = None, num_cpus: int | None = None) -> Any:
    """Join the cluster at ``address`` (``auto``, ``ray://...``), or start Ray on this
    machine's cores. Idempotent: a process that already joined keeps its cluster."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    options: dict[str, Any] = {
        "include_dashboard": False,
        "configure_logging": False,
        "log_to_driver": False,
    }
    if address:
        options["address"] = address
    else:
        options["num_cpus"] = num_cpus or os.cpu_count() or 1
        # Ray starts its workers 15 nice levels below the driver; a collector is half
        # of the run, not background work, and would otherwise lose its core to any
        # other process on the machine. (A cluster keeps its own setting.)
        options["_system_config"] = {"worker_niceness": 0}
    if address:
        check_reachable(address)  # Ray alone would retry for many minutes
    try:
        with _keep_signal_handlers():
            ray.init(**options)
    except (ConnectionError, RuntimeError, ValueError) as error:
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise RayUnavailableError(f"cannot start or join {where}: {first}") from None
    return ray


def weights_blob(modules: dict[str, torch.nn.Module]) -> bytes:
    """Every module's parameters and buffers as one safetensors payload."""
    from safetensors.torch import save

    tensors = {
        f"{name}/{key}": tensor.detach().contiguous()
        for name, module in modules.items()
        for key, tensor in _tensors(module)
    }
    return save(tensors)


def _tensors(module: torch.nn.Module) -> list[tuple[str, torch.Tensor]]:
    """Parameters (a tied one once: GATv2's shared source/target weights) and buffers."""
    return [*module.named_parameters(), *module.named_buffers()]


def load_weights_blob(modules: dict[str, torch.nn.Module], blob: bytes) -> None:
    """Copy a :func:`weights_blob` into ``modules`` in place; modules it does not
    hold keep their weights (only changed modules are sent)."""
    from safetensors.torch import load

    tensors = load(blob)
    with torch.no_grad():
        for name, module in modules.items():
            for key, target in _tensors(module):
                source = tensors.get(f"{name}/{key}")
                if source is not None:
                    target.copy_(source)


def _versions(module: torch.nn.Module) -> tuple[int, ...]:
    """Changes whenever a tensor of the module is written in place (an optimiser
    step, a load): torch's version counters, as the recommender's score cache uses."""
    return tuple(tensor._version for _, tensor in _tensors(module))


class _ShareActor:
    """The body of one Ray actor: a share built by ``builder(**kwargs)``."""

    def __init__(self, builder: ShareBuilder, kwargs: dict[str, Any]) -> None:
        torch.set_num_threads(1)  # one core per actor
        self._collect_share, self._modules = builder(**kwargs)

    def collect(self, blob: bytes) -> Share:
        load_weights_blob(self._modules, blob)
        with fewer_collections():
            return self._collect_share()

    def pid(self) -> int:
        return os.getpid()


class RayRollouts:
    """Shares collected by Ray actors, one per ``builder`` keyword set.

    ``learner`` are the driver's modules whose weights the actors act with (sent each
    :meth:`collect`); ``shares`` the keyword arguments of ``builder`` for each actor.
    ``reseed(kwargs, restart)`` returns the keywords of a replacement actor. With
    ``local`` the driver collects its own share (the first) while the actors collect
    theirs.
    """

    def __init__(
        self,
        learner: dict[str, torch.nn.Module],
        builder: ShareBuilder,
        shares: list[dict[str, Any]],
        reseed: Callable[[dict[str, Any], int], dict[str, Any]] = lambda kwargs, n: kwargs,
        address: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        local: Callable[[], Share] | None = None,
    ) -> None:
        self._check(shares, local)
        self._local = local
        self.learner = learner
        self.actors: list[Any] = []
        self.restarts = 0
        self.bytes_per_update = 0
        self._sent: dict[str, tuple[int, ...]] = {}  # module versions the actors have
        if not shares:  # one collector in all: this process (Ray is not started)
            return
        # Locally, room for every actor even beyond the cores (they then share them).
        local_cpus = max(len(shares), os.cpu_count() or 1)
        self._ray = start_ray(address, num_cpus=None if address else local_cpus)
        cpus = self._ray.cluster_resources().get("CPU", 0)
        if len(shares) > cpus:  # the missing actors would wait for a core forever
            raise RayUnavailableError(
                f"the Ray cluster has {cpus:g} CPUs and the run asks for {len(shares)} "
                "actors of one CPU each; lower --rollout-workers or add machines"
            )
        self._builder = builder
        self._shares = list(shares)
        self._reseed = reseed
        self._timeout_s = timeout_s
        self._remote = self._ray.remote(num_cpus=1)(_ShareActor)
        self.actors = [self._spawn(kwargs) for kwargs in self._shares]
        # Wait until the actors are built (imports, environments): start-up belongs to
        # the run's start, not to its first update. An actor that failed to build
        # reads as ready here and is dealt with by the first collection.
        self._ray.wait(
            [actor.pid.remote() for actor in self.actors],
            num_returns=len(self.actors),
            timeout=timeout_s,
        )

    def _check(self, shares: list[dict[str, Any]], local: Callable[[], Share] | None) -> None:
        """Refuse, before Ray starts, what this kind of collection cannot do."""

    def _spawn(self, kwargs: dict[str, Any]) -> Any:
        return self._remote.remote(self._builder, kwargs)

    def collect(self) -> list[Share]:
        if not self.actors:
            return [self._local()] if self._local is not None else []
        pending = self._start()
        own = [self._local()] if self._local is not None else []
        return [*own, *self._gather(pending)]

    def _start(self) -> dict[int, Any]:
        """Ask every actor for its share with the learner's weights as they are now."""
        # Only the modules written since the last collection (frozen skills travel
        # once), in one put however many actors read it. The bytes are copied into the
        # object store here, so the learner may update while the actors collect.
        versions = {name: _versions(module) for name, module in self.learner.items()}
        changed = {n: m for n, m in self.learner.items() if versions[n] != self._sent.get(n)}
        blob = weights_blob(changed)
        self._sent = versions
        self.bytes_per_update = len(blob)
        ref = self._ray.put(blob)
        return {index: actor.collect.remote(ref) for index, actor in enumerate(self.actors)}

    def _gather(self, pending: dict[int, Any]) -> list[Share]:
        """Every asked actor's share, in order; a dead or silent actor is replaced and
        asked again (with all the weights: a new actor has none)."""
        ray = self._ray
        results: dict[int, Share] = {}
        while pending:
            index, future = next(iter(pending.items()))
            try:
                results[index] = ray.get(future, timeout=self._timeout_s)
                del pending[index]
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError) as error:
                everything = ray.put(weights_blob(self.learner))
                pending[index] = self._replace(index, error).collect.remote(everything)
            except ray.exceptions.RayTaskError as error:
                raise CollectorError(f"a Ray rollout actor failed: {_last_line(error)}") from None
        return [results[index] for index in range(len(self.actors))]

    def _replace(self, index: int, error: Exception) -> Any:
        """A fresh actor for share ``index`` after its actor died (or hung)."""
        self.restarts += 1
        if self.restarts > MAX_RESTARTS:
            times = "1 time" if self.restarts == 1 else f"{self.restarts} times"
            raise CollectorError(
                f"Ray rollout actors died {times} ({_last_line(error)}); check the cluster's logs"
            )
        self._kill(self.actors[index])
        self._shares[index] = self._reseed(self._shares[index], self.restarts)
        self.actors[index] = self._spawn(self._shares[index])
        return self.actors[index]

    def _kill(self, actor: Any) -> None:
        with contextlib.suppress(Exception):  # already gone
            self._ray.kill(actor, no_restart=True)

    def pids(self) -> list[int]:
        """The actors' process ids (tests kill one)."""
        return self._ray.get([actor.pid.remote() for actor in self.actors])

    def close(self) -> None:
        for actor in self.actors:
            self._kill(actor)
        self.actors = []


class OverlappedRayRollouts(RayRollouts):
    """Ray actors that collect the next batch while the learner updates on the last
    (``--overlap-rollouts``): asynchronous PPO with one update of policy lag.

    The actors own every environment (with ``--rollout-workers 1``, one actor owns
    them all); this process collects nothing. :meth:`collect` returns the batch
    collected since the last call (the first call collects one first) and starts the
    next one with the learner's weights as they are now. The weights travel as bytes
    in the object store, so the update that follows cannot change what the actors act
    with: each batch comes from the weights one update before those it updates.
    """

    _pending: dict[int, Any] | None = None  # the batch being collected

    def _check(self, shares: list[dict[str, Any]], local: Callable[[], Share] | None) -> None:
        if not shares:
            raise ValueError("overlapped rollouts need at least one actor's share")
        if local is not None:
            raise ValueError("overlapped rollouts collect nothing in this process")

    def collect(self) -> list[Share]:
        pending = self._pending if self._pending is not None else self._start()
        self._pending = None  # taken, even if gathering it fails
        shares = self._gather(pending)
        self._pending = self._start()
        return shares

    def close(self) -> None:
        self._pending = None  # a batch nobody will read: its actors are killed
        super().close()


def _last_line(error: BaseException) -> str:
    lines = [line for line in str(error).strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else type(error).__name__


__all__ = [
    "BACKENDS",
    "INSTALL_HINT",
    "MAX_RESTARTS",
    "OverlappedRayRollouts",
    "RayRollouts",
    "RayUnavailableError",
    "load_weights_blob",
    "require_ray",
    "start_ray",
    "weights_blob",
]
