"""Starting Ray for the study and calibration executors: one place for how a local cluster is started."""

from __future__ import annotations

import os
from typing import Any

LOCAL_START_WAIT_S = 120
"""Seconds a local Ray cluster's start may take before Ray gives up (its own default is 30 s, which a busy
2-core machine exceeds: its GCS server publishes its port only once started). An explicit
``RAY_gcs_server_port_wait_time_s`` in the environment wins."""


def init_ray(ray: Any, address: str | None, workers: int) -> None:
    """``ray.init`` without the dashboard or worker logs: a local cluster of ``workers`` CPUs when
    ``address`` is None (given :data:`LOCAL_START_WAIT_S` to start), else the cluster at ``address``."""
    if address is None:
        os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(LOCAL_START_WAIT_S))
    ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
             log_to_driver=False)
