"""The quaternion helpers are MuJoCo's mju_* and give the numbers the hand-written ones gave.

The expected values below were computed with the hand-written Hamilton product, axis-angle
quaternion, vector rotation and rotation-error code these helpers replaced; the camera perturbation
is checked end to end on a small model (a camera on a rotated body), one mode at a time.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from anchoralign.sim.perturbations.base import SimContext, axis_angle_quat, quat_conj, quat_mul, rotate_vec
from anchoralign.sim.perturbations.model_axes import Camera

QA = np.array([0.9, 0.1, 0.3, -0.2]) / np.linalg.norm([0.9, 0.1, 0.3, -0.2])
QB = np.array([-0.3, 0.5, -0.7, 0.4]) / np.linalg.norm([-0.3, 0.5, -0.7, 0.4])


def test_product_axis_angle_rotation_and_conjugate():
    np.testing.assert_allclose(quat_mul(QA, QB), [-0.03093441124448737, 0.4124588165931639, -0.8867864556753027,
                                                  0.2062294082965821], atol=1e-12)
    np.testing.assert_allclose(axis_angle_quat([1, 2, -0.5], 0.7), [0.9393727128473789, 0.14965287221895227,
                                                                     0.29930574443790453, -0.07482643610947613], atol=1e-12)
    np.testing.assert_allclose(rotate_vec(QB, [0.3, -1.2, 0.8]), [1.1262626262626263, -0.701010101010101,
                                                                  0.6404040404040405], atol=1e-12)
    np.testing.assert_allclose(quat_conj(QA), QA * [1, -1, -1, -1], atol=0)
    np.testing.assert_allclose(quat_mul(QA, quat_conj(QA)), [1, 0, 0, 0], atol=1e-12)


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def test_expert_rotation_error():
    from anchoralign.sim.tabletop.expert import _rot_error

    np.testing.assert_allclose(_rot_error(_rz(0.4) @ _rx(2.5), _rx(-0.3)),
                               [2.7493098986828546, 0.5573127071863462, 0.09612347099995765], atol=1e-12)
    np.testing.assert_allclose(_rot_error(_rz(3.0), np.eye(3)), [0, 0, 3.0], atol=1e-12)
    np.testing.assert_allclose(_rot_error(_rx(0.2), _rx(0.2)), [0, 0, 0], atol=1e-12)


def test_libero_state_axis_angle_is_robosuites():
    # LIBERO's state convention (docs/design.md §7.1): robosuite's quat2axisangle, angles above pi kept
    from robosuite.utils.transform_utils import quat2axisangle as robosuite_q2aa

    from anchoralign.sim.libero.protocol import quat2axisangle

    cases = {(0.1, 0.2, 0.3, 0.927): [0.20501336844020202, 0.41002673688040403, 0.6150401053206059],
             (0.6, -0.3, 0.2, -0.714): [4.055140728494585, -2.0275703642472926, 1.351713576164862],
             (0.0, 0.0, 0.0, 1.0): [0, 0, 0]}
    for q, want in cases.items():
        np.testing.assert_allclose(quat2axisangle(np.array(q)), want, atol=1e-12)
        np.testing.assert_allclose(robosuite_q2aa(np.array(q)), want, atol=1e-12)


XML = """<mujoco><worldbody><body name="rig" pos="0.5 -0.2 1.1" quat="0.9 0.1 0.3 -0.2">
<camera name="front" pos="0.3 0.1 0.2" quat="0.7 -0.2 0.6 0.1"/><geom size="0.01"/></body></worldbody></mujoco>"""

CAMERA = {  # mode -> (cam_pos, cam_quat) in the parent body's frame after Camera(5, seed=3), rng seed 11
    "azimuth": ([-0.22167878586869355, 0.804379813251079, -0.25978197946520926],
                [0.4320571444530339, -0.741398049370472, 0.46798750423464924, 0.21128949854872964]),
    "elevation": ([0.09805155856041776, 0.1004412584591652, 0.29817961027127715],
                  [0.8132157870294126, -0.2272930240145276, 0.5274238254935658, 0.09403229903707139]),
    "distance": ([0.7705263157894738, 0.21684210526315786, 0.9105263157894739],
                 [0.737864787372622, -0.21081851067789198, 0.6324555320336758, 0.105409255338946]),
    "jitter": ([0.3, 0.1, 0.2], [0.6964523268492242, -0.1591089422652006, 0.6992664186613864, 0.025787141175967566]),
}


@pytest.mark.mujoco
@pytest.mark.parametrize("mode", sorted(CAMERA))
def test_camera_perturbation_moves_the_camera_as_before(mode):
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    Camera(5, seed=3, modes=[mode]).apply_model(SimContext(m, d, "front", workspace_center=(0.1, 0.0, 0.8)),
                                                np.random.default_rng(11))
    pos, quat = CAMERA[mode]
    np.testing.assert_allclose(m.cam_pos[0], pos, atol=1e-12)
    np.testing.assert_allclose(m.cam_quat[0], quat, atol=1e-12)
