"""Test session set-up.

``INSGPS_REQUIRE_ROS=1`` (set by ``.ci/run``): the live ROS 2 tests must run, so a
session where rclpy cannot be imported fails at once instead of skipping them.
"""

from __future__ import annotations

import os

import pytest


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("INSGPS_REQUIRE_ROS") == "1":
        try:
            import rclpy  # noqa: F401
        except ImportError as exc:
            raise pytest.UsageError(
                f"INSGPS_REQUIRE_ROS=1 but rclpy is not importable ({exc}): "
                "run the tests in .venv (make test)"
            ) from None


@pytest.fixture
def domain_id():
    """A ROS_DOMAIN_ID private to this test (see ``live.free_domain_id``), released after it."""
    from live import free_domain_id, release_domain_id

    domain = free_domain_id()
    yield domain
    release_domain_id(domain)
