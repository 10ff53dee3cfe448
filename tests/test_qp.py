"""The QP of Eq. (2): the certified active-set shortcut and the solver, against brute force."""

import itertools

import numpy as np
import pytest

from filter import qp


def brute_force_qp(u_des, a, b, u_max):
    """Minimiser of |u - u_des|^2 s.t. a u >= b, |u_i| <= u_max, by enumerating every set of at most
    3 independent constraints held with equality (the optimum of a 3-unknown QP has one); None if
    infeasible."""
    g = np.concatenate([a, -np.eye(3), np.eye(3)])
    d = np.concatenate([b, np.full(6, -u_max)])
    best, best_cost = None, np.inf
    for k in range(4):
        for subset in itertools.combinations(range(g.shape[0]), k):
            rows = list(subset)
            if rows:
                gs = g[rows]
                gram = gs @ gs.T
                if np.linalg.matrix_rank(gram, tol=1e-9 * max(1.0, np.abs(gram).max())) < k:
                    continue
                u = u_des + gs.T @ np.linalg.solve(gram, d[rows] - gs @ u_des)
            else:
                u = u_des.copy()
            if (g @ u - d).min() >= -1e-9 * (1 + np.abs(d).max()):
                cost = float(np.sum((u - u_des) ** 2))
                if cost < best_cost - 1e-15:
                    best, best_cost = u, cost
    return best


def random_qp(rng, m):
    u_max = 5.0
    u_des = rng.uniform(-8, 8, 3)
    a = rng.normal(size=(m, 3)) * rng.uniform(0.1, 3.0, (m, 1))
    if m >= 2 and rng.random() < 0.4:  # near-parallel rows, as neighbouring splats of one wall give
        a[1] = a[0] * rng.uniform(0.9, 1.1) + rng.normal(size=3) * 1e-6
    x0 = rng.uniform(-u_max, u_max, 3) * rng.uniform(0.2, 1.0)  # feasible point most of the time
    b = a @ x0 - rng.uniform(-0.5, 2.0, m)
    return u_des, a, b, u_max


@pytest.mark.parametrize("guess", [qp.certified_guess, qp.certified_guess_numpy])
@pytest.mark.parametrize("m", [1, 2, 3, 5, 12])
def test_certified_guess_returns_only_the_optimum(m, guess):
    rng = np.random.default_rng(m)
    found, trials = 0, 300 if m <= 5 else 100
    for _ in range(trials):
        u_des, a, b, u_max = random_qp(rng, m)
        start = rng.choice(m, size=min(m, int(rng.integers(0, 4))), replace=False)
        u = guess(u_des, a, b, u_max, start)
        ref = brute_force_qp(u_des, a, b, u_max)
        if u is None:
            continue  # it may give up; the solver then answers
        found += 1
        assert ref is not None, "a certified point for an infeasible QP"
        np.testing.assert_allclose(u, ref, atol=1e-6 * (1 + np.abs(ref).max()))
        assert np.abs(u).max() <= u_max
    assert found > trials // 4  # a shortcut worth having: many small QPs are answered without the solver


@pytest.mark.skipif(qp._compiled is None, reason="the compiled twin was not built (no C compiler)")
@pytest.mark.parametrize("m", [0, 1, 2, 4, 12, 60])
def test_compiled_certified_guess_matches_the_numpy_reference(m):
    rng = np.random.default_rng(200 + m)
    n_found = 0
    for _ in range(400):
        u_des, a, b, u_max = random_qp(rng, m) if m else (rng.uniform(-8, 8, 3), np.zeros((0, 3)), np.zeros(0), 5.0)
        start = rng.choice(m, size=min(m, int(rng.integers(0, 5))), replace=False) if m else np.zeros(0, np.int64)
        got, ref = qp.certified_guess(u_des, a, b, u_max, start), qp.certified_guess_numpy(u_des, a, b, u_max, start)
        assert (got is None) == (ref is None)
        if ref is not None:
            n_found += 1
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    assert n_found > 50 or m > 12  # with 60 random rows neither finds a point: agreeing on None is the check
    with pytest.raises(IndexError):
        qp._compiled.certified_guess(np.zeros(3), np.zeros(3), np.zeros(1), 5.0, qp.ROW_TOLERANCE,
                                     np.array([7], dtype=np.int64), np.empty(3))


@pytest.mark.parametrize("m", [1, 3, 8])
def test_solve_hard_with_and_without_a_guess_matches_brute_force(m):
    rng = np.random.default_rng(100 + m)
    for _ in range(150):
        u_des, a, b, u_max = random_qp(rng, m)
        ref = brute_force_qp(u_des, a, b, u_max)
        for guess in (None, np.arange(min(m, 2))):
            out = qp.solve_hard(u_des, a, b, u_max, guess)
            if ref is None:
                assert out.status != "optimal"
                continue
            assert out.status == "optimal"
            np.testing.assert_allclose(out.u, ref, atol=1e-6 * (1 + np.abs(ref).max()))


def test_gram_solve_matches_linear_algebra_and_refuses_dependent_rows():
    rng = np.random.default_rng(7)
    for n in (1, 2, 3):
        for _ in range(200):
            g = rng.normal(size=(n, 3))
            r = rng.normal(size=n)
            x = qp._solve_spd(g @ g.T, r)
            np.testing.assert_allclose(x, np.linalg.solve(g @ g.T, r), rtol=1e-8, atol=1e-10)
    for n in (2, 3):
        g = rng.normal(size=(n, 3))
        g[-1] = 2.0 * g[0]
        assert qp._solve_spd(g @ g.T, np.ones(n)) is None
    assert qp._solve_spd(np.zeros((1, 1)), np.ones(1)) is None
