"""The change representation of models/skeleton_ae.py: innovations against a leak toward the anchor,
their inverse and the leaky running sums, against frame-by-frame twins."""

from __future__ import annotations

import pytest
import torch

from skelgen4d.models.skeleton_ae import assemble_poses, frame_changes, leaky_cumsum


@pytest.mark.parametrize("leak", [1.0, 0.9])
def test_leaky_changes_invert_exactly_against_a_frame_by_frame_twin(leak: float) -> None:
    """Innovations ``P_t - A - leak (P_{t-1} - A)`` (non-root rotations; plain changes elsewhere)
    against a loop over frames; assembling them (from the anchor, or teacher-forced from the true
    previous frames) gives the poses back, and a rollout's leaky sums match the twin's recursion."""
    torch.manual_seed(0)
    P = torch.randn(2, 12, 4, 6, dtype=torch.float64)  # (B, T, J, 6)
    lam = torch.ones(4, 6, dtype=torch.float64)  # (J, 6): the leak on the non-root joints' rotations
    lam[1:, :3] = leak
    twin = torch.zeros_like(P)
    for t in range(1, P.shape[1]):
        twin[:, t] = P[:, t] - (P[:, 0] + lam * (P[:, t - 1] - P[:, 0]))
    twin[:, :, 0, [3, 5]] = 0.0  # the root's horizontal channels travel as steps
    D = frame_changes(P, leak)
    torch.testing.assert_close(D, twin)
    steps = torch.cat([torch.zeros_like(P[:, :1, 0, :2]), P[:, 1:, 0][..., [3, 5]] - P[:, :-1, 0][..., [3, 5]]], 1)
    previous = torch.cat([P[:, :1], P[:, :-1]], dim=1)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, None, leak), P)
    torch.testing.assert_close(assemble_poses(P[:, 0], D, steps, previous, leak), P)

    x, start = torch.randn(2, 9, 4, 6, dtype=torch.float64), torch.randn(2, 4, 6, dtype=torch.float64)
    s, sums = start, []
    for t in range(x.shape[1]):
        s = lam * s + x[:, t]
        sums.append(s)
    torch.testing.assert_close(leaky_cumsum(x, leak, start), torch.stack(sums, 1))
