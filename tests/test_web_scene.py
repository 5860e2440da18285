"""The web scene draws URDF robots through ``viser.extras.ViserUrdf`` (issue 4), posed from Pinocchio's q."""

from __future__ import annotations

import numpy as np
import pytest
import viser

from teleop_lab.shared import robots
from teleop_lab.web.scene import RobotView
from tests.harness.data import robot_data_dir
from tests.harness.net import free_port


@pytest.mark.skipif(robot_data_dir() is None, reason="example-robot-data is not installed")
def test_urdf_robot_is_drawn_by_viser_urdf_and_follows_q() -> None:
    path = robot_data_dir() / "double_pendulum_description" / "urdf" / "double_pendulum_simple.urdf"
    robot = robots.from_urdf(path)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = RobotView(server, robot, "/slave/arm", (230, 120, 40))
        assert view._urdf is not None, "the URDF robot fell back to the simple drawing"
        urdf, index = view._urdf
        assert sorted(index.tolist()) == list(range(robot.model.nq))  # every Pinocchio joint mapped
        frames = urdf._joint_frames
        before = [np.array(f.wxyz) for f in frames]
        q = np.array([0.7, -0.4])[: robot.model.nq]
        view.update(q)
        after = [np.array(f.wxyz) for f in frames]
        # Each actuated joint's frame turns by that joint's own Pinocchio coordinate (model order
        # mapped to yourdfpy's); fixed joints do not move.
        turned = 0
        for joint, a, b in zip(urdf._joint_map_values, after, before, strict=True):
            if joint.type == "fixed":
                assert np.allclose(a, b), joint.name
                continue
            angle = 2 * np.arccos(np.clip(abs(a[0]), 0.0, 1.0))
            expected = abs(q[robot.model.getJointId(joint.name) - 1])
            assert angle == pytest.approx(expected, abs=1e-6), (joint.name, angle, expected)
            turned += 1
        assert turned == robot.model.nq
    finally:
        server.stop()
