"""A few cases of the live hostile matrix (``bench/hostile.py``, ``make fuzz``) over real DDS.

A ``fusion_node`` (internal INS) fed by ``insgps play`` of a simulated bag while the
test process publishes on its inputs, on a domain of its own. On main each of these
ended the node (truncated CDR, garbage) or spoiled its output for good (1e300, one
far stamp, a second publisher in wall-clock time, a NaN set_pose), or lost genuine
samples (a burst of 10,000 copies of a sample). Each asserts the issue's
acceptance: alive and exit 0, the outputs at the IMU rate to the end, none not
finite, less than 1 cm from the offline replay of the same bag, a few log lines.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import hostile

pytestmark = pytest.mark.live


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """The bag, the parameter file, the offline reference and the fix stamps (hostile.prepare)."""
    return hostile.prepare(tmp_path_factory.mktemp("hostile"))


@pytest.mark.parametrize(
    "case",
    [
        "imu_first_20_bytes",
        "imu_300_random_bytes",
        "imu_accel_1e300",
        "imu_stamp_5s_back",
        "imu_second_publisher_wall_clock",
        "imu_10000_duplicates",
        "pose_position_nan",
    ],
)
def test_fusion_node_survives_a_hostile_message(prepared, domain_id, case):
    r = hostile.run_case(hostile.BY_NAME[case], *prepared, domain_id)
    assert r.ok, (r, r.lines)
