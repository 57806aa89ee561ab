"""Starting Ray for the study and calibration executors: one place for how a local cluster is started."""

from __future__ import annotations

import logging
import os
from typing import Any

log = logging.getLogger(__name__)

LOCAL_START_WAIT_S = 120
"""Seconds a local Ray cluster's start may take before Ray gives up (its own default is 30 s, which a busy
2-core machine exceeds: its GCS server publishes its port only once started). An explicit
``RAY_gcs_server_port_wait_time_s`` in the environment wins."""

LOCAL_START_TRIES = 2
"""Starts of a local cluster tried before its error is raised. On a loaded 2-core machine a local start
has been seen to fail once and succeed on the next try: its GCS server never wrote its port file (a
RuntimeError), or its raylet did not register within Ray's fixed 30 s ("The current node timed out during
startup", a plain Exception)."""


def init_ray(ray: Any, address: str | None, workers: int) -> None:
    """``ray.init`` without the dashboard or worker logs: a local cluster of ``workers`` CPUs when
    ``address`` is None (given :data:`LOCAL_START_WAIT_S` to start, and :data:`LOCAL_START_TRIES` tries:
    a failed try is shut down and logged), else the cluster at ``address`` (one try: its errors are the
    cluster's, such as a wrong address)."""
    kwargs = {"address": address, "num_cpus": None if address else workers, "include_dashboard": False,
              "log_to_driver": False}
    if address is not None:
        ray.init(**kwargs)
        return
    os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(LOCAL_START_WAIT_S))
    for attempt in range(1, LOCAL_START_TRIES + 1):
        try:
            ray.init(**kwargs)
            return
        except Exception as exc:  # Ray raises RuntimeError or a plain Exception for a start that timed out
            if attempt == LOCAL_START_TRIES:
                raise
            log.warning("a local Ray cluster did not start (%s); trying again (%d of %d)", exc, attempt + 1,
                        LOCAL_START_TRIES)
            ray.shutdown()
