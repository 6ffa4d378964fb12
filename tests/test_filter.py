import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from edge.config import FilterSection
from edge.pipeline.kalman import INITIAL_VELOCITY_VAR, JointFilter, process_noise
from tests.conftest import make_frames


@pytest.mark.parametrize("model", ["constant_velocity", "constant_acceleration"])
def test_matches_filterpy_per_coordinate(model):
    """The vectorised filter runs, coordinate by coordinate, exactly filterpy's KalmanFilter equations."""
    cfg = FilterSection(motion_model=model, gate_sigma=1e9)
    order = 2 if model == "constant_velocity" else 3
    rng = np.random.default_rng(0)
    frames = make_frames(60, joints=3, rate=100) + rng.normal(0, 0.01, (60, 3, 3)).astype(np.float32)
    times = np.cumsum(rng.uniform(0.005, 0.015, 60))  # jittered capture times
    valid = rng.random((60, 3)) > 0.3
    valid[0] = True
    ours = JointFilter(3, cfg)
    out = [ours.step(t, f, v) for t, f, v in zip(times, frames, valid)]

    for joint in range(3):
        for axis in range(3):
            kf = KalmanFilter(dim_x=order, dim_z=1)
            kf.x = np.zeros((order, 1))
            kf.x[0, 0] = frames[0, joint, axis]
            kf.P = np.diag([cfg.measurement_std**2, INITIAL_VELOCITY_VAR, 100.0][:order])
            kf.H = np.eye(1, order)
            kf.R = np.array([[cfg.measurement_std**2]])
            for i in range(1, 60):
                dt = times[i] - times[i - 1]
                kf.F = np.eye(order) + np.diag([dt] * (order - 1), 1)
                if order == 3:
                    kf.F[0, 2] = 0.5 * dt * dt
                kf.Q = Q_discrete_white_noise(dim=order, dt=dt, var=cfg.process_std**2)
                kf.predict()
                if valid[i, joint]:
                    kf.update(np.array([[frames[i, joint, axis]]]))
                assert out[i].positions[joint, axis] == pytest.approx(kf.x[0, 0], abs=1e-5)
            np.testing.assert_allclose(ours.P[3 * joint + axis], kf.P, rtol=1e-6)
            np.testing.assert_allclose(ours.x[3 * joint + axis], kf.x[:, 0], rtol=1e-6, atol=1e-9)


def test_missing_joint_is_filled_and_its_variance_grows():
    f = JointFilter(17, FilterSection())
    frames = make_frames(80, rate=100)
    valid = np.ones(17, bool)
    for i in range(40):
        f.step(i / 100, frames[i], valid)
    var_seen = f.step(0.40, frames[40], valid).variance[5]
    gone = valid.copy()
    gone[5] = False
    variances, errors = [], []
    for i in range(41, 80):
        out = f.step(i / 100, frames[i], gone)
        variances.append(out.variance[5])
        errors.append(np.linalg.norm(out.positions[5] - frames[i, 5]))
    assert np.all(np.diff(variances) > 0) and variances[0] > var_seen
    assert np.isfinite(out.positions).all()
    assert errors[4] < 0.05  # filled by its motion for a while (smooth synthetic motion)


def test_outlier_is_gated_then_reinitialised_after_repeats():
    cfg = FilterSection(gate_sigma=6.0, reinit_after=3)
    f = JointFilter(2, cfg)
    valid = np.ones(2, bool)
    pos = np.zeros((2, 3), np.float32)
    for i in range(20):
        f.step(i / 100, pos, valid)
    jump = pos.copy()
    jump[1] = [1.0, 0, 0]  # joint 1 teleports a metre
    o1 = f.step(0.20, jump, valid)
    assert o1.outliers.tolist() == [False, True]
    assert np.linalg.norm(o1.positions[1]) < 0.05  # not followed
    f.step(0.21, jump, valid)
    o3 = f.step(0.22, jump, valid)
    assert o3.reinitialised.tolist() == [False, True]
    assert o3.positions[1, 0] == pytest.approx(1.0)


def test_first_frame_with_missing_joints():
    f = JointFilter(3, FilterSection())
    pos = np.array([[0, 0, 0], [1, 0, 0], [np.nan, np.nan, np.nan]], np.float32)
    out = f.step(0.0, pos, np.array([True, True, False]))
    assert np.isfinite(out.positions).all() and out.variance[2] > 0.5
    later = f.step(0.01, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32), np.ones(3, bool))
    assert later.positions[2].tolist() == pytest.approx([0, 1, 0])  # first sight initialises it


@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("dt", [1 / 240, 1 / 30, 0.2])
def test_process_noise_is_filterpys(order, dt):
    np.testing.assert_allclose(process_noise(dt, order, 7.0), Q_discrete_white_noise(dim=order, dt=dt, var=7.0))
