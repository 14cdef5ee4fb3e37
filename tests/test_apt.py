"""APTs are evaluated by time; malformed ones are refused with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from agents.apt import APT, check_apt, evaluate_apts


def make_apt(t0: float = 1.0, h: float = 0.2, K: int = 5, agent_id: int = 3) -> APT:
    points = np.stack([np.arange(1, K + 1, dtype=float), np.zeros(K), np.full(K, 1.0)], axis=1)
    return APT(agent_id=agent_id, t0=t0, h=h, points=points)


def test_points_belong_to_their_times() -> None:
    apt = make_apt()
    times = 1.0 + 0.2 * np.arange(1, 6)
    np.testing.assert_allclose(apt.at(times), apt.points, atol=1e-12)


def test_interpolates_and_holds_the_ends() -> None:
    apt = make_apt()
    got = apt.at(np.array([1.3, 0.0, 1.1, 5.0]))
    np.testing.assert_allclose(got[0], [1.5, 0, 1])  # halfway between points 1 and 2
    np.testing.assert_allclose(got[1], apt.points[0])  # before the start: first point
    np.testing.assert_allclose(got[2], apt.points[0])  # t0 itself is before the first point
    np.testing.assert_allclose(got[3], apt.points[-1])  # past the end: last point held


def test_an_old_message_is_shifted_by_its_age() -> None:
    apt = make_apt(t0=1.0)
    # A receiver planning at t = 1.4 asks for 1.6, 1.8: points 3 and 4 (0-based 2, 3).
    np.testing.assert_allclose(apt.at(np.array([1.6, 1.8])), apt.points[2:4], atol=1e-12)


def test_batched_evaluation_matches_single() -> None:
    apts = [make_apt(t0=0.9, K=5), make_apt(t0=1.05, h=0.1, K=5), make_apt(K=3), make_apt(K=1)]
    times = np.linspace(0.5, 2.5, 17)
    batch = evaluate_apts(apts, times)
    for a, got in zip(apts, batch, strict=True):
        np.testing.assert_allclose(got, a.at(times), atol=1e-12)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda a: APT(a.agent_id, a.t0, a.h, a.points * np.nan), "nan"),
        (lambda a: APT(a.agent_id, a.t0, a.h, np.where(a.points > 2, np.inf, a.points)), "inf"),
        (lambda a: APT(a.agent_id, a.t0, a.h, a.points[:, :2]), "shape"),
        (lambda a: APT(a.agent_id, a.t0, a.h, a.points.ravel()), "shape"),
        (lambda a: APT(a.agent_id, a.t0, a.h, np.zeros((0, 3))), "shape"),
        (lambda a: APT(a.agent_id, a.t0, 0.0, a.points), "time"),
        (lambda a: APT(a.agent_id, float("nan"), a.h, a.points), "time"),
        (lambda a: APT(a.agent_id, a.t0, a.h, a.points, margin=-1.0), "margin"),
        (lambda a: "not an apt", "type"),
    ],
)
def test_malformed_apts_are_refused(mutate, reason: str) -> None:
    assert check_apt(mutate(make_apt())) == reason


def test_expected_length_is_checked() -> None:
    assert check_apt(make_apt(K=5), K_expected=5) is None
    assert check_apt(make_apt(K=5), K_expected=15) == "shape"
