"""dask.distributed for ``--backend dask``: connect to a scheduler, or start a LocalCluster.

The connection timeout is ``timeout_s``, else the environment variable ``DATAGEN_DASK_TIMEOUT_S``, else
:data:`DEFAULT_TIMEOUT_S` (20 s): a scheduler that does not answer, or answers without any worker, within
it raises :class:`ClusterError` with a one-line message naming the address.
"""

from __future__ import annotations

import logging
import math
import os

from ..errors import DatagenError

__all__ = ["dask_client", "ClusterError", "connect_timeout", "DEFAULT_TIMEOUT_S", "ENV_TIMEOUT"]

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 20.0
ENV_TIMEOUT = "DATAGEN_DASK_TIMEOUT_S"


class ClusterError(DatagenError, RuntimeError):
    """The dask scheduler cannot be reached or dask is not installed."""


def connect_timeout(timeout_s: float | None = None) -> float:
    """Seconds to wait for a scheduler: ``timeout_s``, else env DATAGEN_DASK_TIMEOUT_S, else 20."""
    source = "timeout_s"
    if timeout_s is None:
        raw = os.environ.get(ENV_TIMEOUT)
        if raw is None or not raw.strip():
            return DEFAULT_TIMEOUT_S
        source = ENV_TIMEOUT
        try:
            timeout_s = float(raw)
        except ValueError:
            raise ClusterError(f"{ENV_TIMEOUT}={raw!r} is not a number of seconds") from None
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ClusterError(f"{source} must be a positive number of seconds, got {timeout_s!r}")
    return float(timeout_s)


def dask_client(address: str | None, n_workers: int = 2, timeout_s: float | None = None):
    """A ``distributed.Client`` on ``address``, or on a new LocalCluster of ``n_workers`` single-threaded
    worker processes when ``address`` is None (close it with ``client.close(); client.cluster.close()``).

    Raises :class:`ClusterError` when dask.distributed is missing, when ``address`` is malformed, or when
    the scheduler does not answer, or has no worker, within :func:`connect_timeout` seconds."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ClusterError("--backend dask needs dask.distributed: pip install 'innovcnn[dask]'") from None
    if address is None:
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", scheduler_kwargs={"dashboard": False})
        log.info("dask: started a LocalCluster with %d single-threaded workers", n_workers)
        return Client(cluster)
    timeout = connect_timeout(timeout_s)
    try:
        client = Client(address, timeout=f"{timeout}s")
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"dask scheduler {address} did not answer within {timeout:g} s "
                           f"({type(exc).__name__}); check --scheduler and that the scheduler runs") from None
    except (ValueError, TypeError) as exc:
        raise ClusterError(f"--scheduler {address!r} is not a dask scheduler address "
                           f"({' '.join(str(exc).split())[:200]})") from None
    except Exception as exc:  # noqa: BLE001 - something answered, but not dask's protocol (garbage frame sizes...)
        raise ClusterError(f"{address} answered, but not as a dask scheduler ({type(exc).__name__}); check "
                           f"--scheduler") from None
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (OSError, TimeoutError):
        client.close()
        raise ClusterError(f"dask scheduler {address} has no worker (waited {timeout:g} s); start "
                           f"'dask worker {address}' on the machines") from None
    log.info("dask: connected to %s (%d workers)", address, len(client.scheduler_info().get("workers", {})))
    return client
