"""Command lines with ROS arguments, split without rclpy (so ``insgps --help`` stays light)."""

from __future__ import annotations

from collections.abc import Sequence


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``argv`` into the command's arguments and the ROS arguments, as rcl delimits them.

    ROS arguments are those after ``--ros-args`` up to ``--`` or the end (the
    section may repeat). Nothing else is handed to rclpy: rcl would also read a
    bare ``FROM:=TO`` outside ``--ros-args`` as a (deprecated) remap rule for
    the whole process, and ``rclpy.utilities.remove_ros_args`` drops it, which
    would take the value of ``--remap FROM:=TO`` away from argparse.

    Returns
    -------
    plain : list of str
        For argparse.
    ros : list of str
        The ROS arguments without the ``--ros-args`` and ``--`` delimiters.
    """
    plain: list[str] = []
    ros: list[str] = []
    in_ros = False
    for a in argv:
        if in_ros:
            if a == "--":
                in_ros = False
            elif a == "--ros-args":
                continue
            else:
                ros.append(a)
        elif a == "--ros-args":
            in_ros = True
        else:
            plain.append(a)
    return plain, ros
