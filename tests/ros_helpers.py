"""Helpers for tests that run real rclpy nodes over real DDS (no mocks)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable
from contextlib import contextmanager

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

_domain_counter = itertools.count()


def fresh_domain_id() -> int:
    """A DDS domain for one test: distinct per test within this process and per process."""
    base = int(os.environ.get("ROS_DOMAIN_ID", "100"))
    return (base + 7 * next(_domain_counter) + 1) % 200 + 20


@contextmanager
def ros_context(domain_id: int | None = None):
    """A private rclpy Context (rclpy's own tests do the same), shut down afterwards."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id if domain_id is not None else fresh_domain_id())
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def spin_until(
    executor: SingleThreadedExecutor,
    condition: Callable[[], bool],
    timeout: float,
    step: float = 0.05,
) -> bool:
    """Spin until ``condition()`` holds or ``timeout`` s pass; True if it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step)
    return condition()


def arrival_rate_hz(times) -> float:
    """Messages per second as a subscriber sees them: 1 / the median gap of the
    arrival times, s.  (A reliable reader delivers in order, so a sample lost once
    holds back the ones after it; such a burst shortens a first-to-last span.)"""
    return 1.0 / float(np.median(np.diff(np.asarray(times, dtype=float))))
