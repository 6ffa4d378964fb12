"""The offline smoother of recorded tracks, against filterpy's and against the truth it must recover."""

import numpy as np
from filterpy.kalman import KalmanFilter

from edge.pipeline.kalman import process_noise, transition
from tests.conftest import make_frames
from trainer.data.smooth import UNKNOWN_VAR, rts_smooth


def test_rts_smooth_is_filterpys_kalman_filter_and_rts_smoother():
    rng = np.random.default_rng(0)
    times = np.cumsum(rng.uniform(0.005, 0.015, 80))  # jittered capture times
    truth = make_frames(80, joints=2, rate=100.0)
    z = truth + rng.normal(0, 0.01, truth.shape)
    measured = rng.random((80, 2)) > 0.2
    measured[0] = True
    ours, _ = rts_smooth(times, z, measured, measurement_std=0.01, process_std=30.0)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.H, kf.R = np.array([[1.0, 0.0]]), np.array([[0.01**2]])
    kf.x, kf.P = np.zeros((2, 1)), np.diag([UNKNOWN_VAR, 1.0])
    xs, ps, fs, qs = [], [], [], []
    for k in range(80):  # one coordinate: joint 1, axis 2
        F = transition(times[k] - times[k - 1], 2) if k else np.eye(2)
        Q = process_noise(times[k] - times[k - 1], 2, 30.0**2) if k else np.zeros((2, 2))
        if k:
            kf.predict(F=F, Q=Q)
        if measured[k, 1]:
            kf.update(np.array([[z[k, 1, 2]]]))
        xs.append(kf.x.copy())
        ps.append(kf.P.copy())
        fs.append(F)
        qs.append(Q)
    # filterpy's smoother takes Fs[k + 1] as the step from frame k to k + 1, as the list holds it
    smoothed, *_ = kf.rts_smoother(np.array(xs), np.array(ps), np.array(fs), np.array(qs))
    np.testing.assert_allclose(ours[:, 1, 2], smoothed[:, 0, 0], atol=1e-5)


def test_a_joint_hidden_where_the_track_begins_is_filled_from_the_frames_after():
    rng = np.random.default_rng(1)
    truth = make_frames(150, joints=17, rate=50.0)
    times = np.arange(150) / 50.0
    z = truth + rng.normal(0, 0.005, truth.shape)
    measured = np.ones((150, 17), bool)
    measured[:30, [13, 16]] = False  # the wrists were hidden for the first 0.6 s
    z[:30, [13, 16]] = z[:30].mean(1, keepdims=True)  # where the live filter had guessed them: the centroid
    smoothed, var = rts_smooth(times, z, measured, measurement_std=0.005)
    live_error = np.linalg.norm(z[:30, [13, 16]] - truth[:30, [13, 16]], axis=-1).mean()
    error = np.linalg.norm(smoothed[:30, [13, 16]] - truth[:30, [13, 16]], axis=-1).mean()
    assert error < 0.25 * live_error, (error, live_error)  # 0.6 s extrapolated back from the frames after
    assert var[:30, 13].max() > var[40:, 13].max()  # and it says where it was less sure
    far = rts_smooth(times, z, np.zeros((150, 17), bool))[1]
    assert far.min() > 1e3  # nothing measured: nothing known
