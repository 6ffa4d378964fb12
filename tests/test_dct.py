import numpy as np
import torch

from edge.model.dct import dct_basis, from_dct, pad_observation, to_dct
from edge.model.motion import pose_features


def test_basis_is_orthonormal():
    b = dct_basis(125, 125, torch.float64)
    assert torch.allclose(b @ b.T, torch.eye(125, dtype=torch.float64), atol=1e-10)
    rows = dct_basis(125, 20, torch.float64)
    assert torch.allclose(rows @ rows.T, torch.eye(20, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(rows, b[:20])


def test_first_row_is_the_mean():
    x = torch.randn(125, 3, dtype=torch.float64)
    c = to_dct(x, dct_basis(125, 20, torch.float64))
    assert torch.allclose(c[0] / np.sqrt(125), x.mean(0))


def test_twenty_rows_reconstruct_real_motion(sample_dataset):
    """The paper keeps L = 20 of 125 rows; on real motion that loses only millimetres."""
    clip = sample_dataset.clips["S01"]["01_01"][:125]
    feats = torch.as_tensor(pose_features(clip), dtype=torch.float64)  # [125, 48]
    basis = dct_basis(125, 20, torch.float64)
    rec = from_dct(to_dct(feats, basis), basis)
    err = (rec - feats).reshape(125, -1, 3).norm(dim=-1)  # per joint, metres
    assert err.mean() < 0.01, err.mean()
    assert err.max() < 0.06, err.max()
    # and fewer rows are clearly worse: the test can fail
    few = dct_basis(125, 3, torch.float64)
    err3 = (from_dct(to_dct(feats, few), few) - feats).reshape(125, -1, 3).norm(dim=-1)
    assert err3.mean() > 3 * err.mean()


def test_pad_observation_repeats_last_frame():
    obs = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3)
    p = pad_observation(obs, 8)
    assert p.shape == (2, 8, 3)
    assert torch.equal(p[:, :5], obs)
    assert torch.equal(p[:, 5:], obs[:, -1:].expand(2, 3, 3))
