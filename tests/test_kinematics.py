"""Eq (1), eq (2) and the world-frame pose update."""

import math

import numpy as np
import pytest

from mwov_hil.model import (
    VehicleParams,
    body_to_wheels,
    forward_kinematics_matrix,
    inverse_kinematics_matrix,
    roller_null_mode,
    wheels_to_body,
)
from mwov_hil.model.kinematics import Odometry
from mwov_hil.model.plant import Plant, PlantConfig

P = VehicleParams()


def test_eq2_after_eq1_is_identity_on_body_velocities():
    j1, j2 = inverse_kinematics_matrix(P), forward_kinematics_matrix(P)
    np.testing.assert_allclose(j2 @ j1, np.eye(3), atol=1e-14)
    rng = np.random.default_rng(1)
    for v in rng.normal(size=(50, 3)):
        np.testing.assert_allclose(wheels_to_body(P, body_to_wheels(P, v)), v, atol=1e-12)


def test_eq2_maps_roller_null_mode_to_zero_and_it_is_the_only_one():
    n = roller_null_mode()
    np.testing.assert_allclose(wheels_to_body(P, n), 0.0, atol=1e-15)
    # rank 3: the null space of eq (2) is exactly one-dimensional, spanned by n
    j2 = forward_kinematics_matrix(P)
    assert np.linalg.matrix_rank(j2) == 3
    _, _, vt = np.linalg.svd(j2)
    assert abs(abs(vt[-1] @ n) / np.linalg.norm(n) - 1.0) < 1e-12
    # and eq (1) never commands it: wheel references are orthogonal to the null mode
    for v in np.random.default_rng(2).normal(size=(20, 3)):
        assert abs(body_to_wheels(P, v) @ n) < 1e-12


def test_wheel_signs_follow_eq1():
    # pure forward motion vy: all wheels turn alike; pure yaw: wheels 1,2 backward, 3,4 forward
    np.testing.assert_allclose(body_to_wheels(P, [0, 1, 0]), np.full(4, 1 / P.wheel_radius_m))
    w = body_to_wheels(P, [0, 0, 1])
    assert w[0] < 0 and w[1] < 0 and w[2] > 0 and w[3] > 0


def _odometry_run(v_body, seconds=4.0, dt=1e-3, phi0=0.0):
    od = Odometry(P, (0.0, 0.0, phi0))
    w = body_to_wheels(P, v_body)
    for k in range(int(round(seconds / dt)) + 1):
        pose = od.update(list(w * k * dt))
    return pose


def test_pure_rotation_leaves_position_unchanged():
    x, y, phi = _odometry_run([0.0, 0.0, 0.7], seconds=3.0)
    assert abs(x) < 1e-12 and abs(y) < 1e-12
    assert phi == pytest.approx(2.1, abs=1e-9)


@pytest.mark.parametrize("phi0", [0.0, 0.9])
def test_translate_while_rotating_follows_the_analytic_arc(phi0):
    v, wz, T = 0.5, 0.8, 4.0
    x, y, phi = _odometry_run([v, 0.0, wz], seconds=T, phi0=phi0)
    # body-frame vx = v with yaw rate wz traces a circle of radius v / wz
    xe = (v / wz) * (math.sin(phi0 + wz * T) - math.sin(phi0))
    ye = (v / wz) * (math.cos(phi0) - math.cos(phi0 + wz * T))
    assert (x, y) == pytest.approx((xe, ye), abs=1e-12)  # the arc update is exact for a constant twist
    assert phi == pytest.approx(phi0 + wz * T, abs=1e-12)


def test_plant_pose_integration_matches_the_analytic_arc_for_nonzero_heading():
    # no friction, no torque, no Coriolis: wheel speeds stay constant, the pose must trace the arc
    nominal = VehicleParams(wheel_friction_nms=0.0)
    plant = Plant(PlantConfig(nominal=nominal, coriolis=False), pose0=(1.0, -2.0, 0.5))
    v, wz = 0.4, -0.6
    plant.state[4:8] = list(body_to_wheels(nominal, [0.0, v, wz]))
    for _ in range(3000):
        plant.step([0.0] * 4, 1e-3)
    x, y, phi = plant.pose
    # body-frame vy = v: world velocity = v * (-sin phi, cos phi)
    xe = 1.0 + (v / wz) * (math.cos(0.5 + wz * 3.0) - math.cos(0.5))
    ye = -2.0 + (v / wz) * (math.sin(0.5 + wz * 3.0) - math.sin(0.5))
    assert (x, y, phi) == pytest.approx((xe, ye, 0.5 + wz * 3.0), abs=1e-10)
