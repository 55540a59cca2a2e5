"""Observer and control design (nodes.core.design): properties, not printed numbers.

The paper's printed A_t and G_l (eq. 48-49) are wrong (ERRATA 2); the gains are checked against
their defining equations and the structure of the error dynamics instead.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.core.design import (
    allocation_matrix,
    b_star,
    canonical_form,
    design_observer,
    eq27,
    lqr_design,
    lyapunov_p2,
    smc_design,
)
from rig.errors import DesignError

A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
B_A8 = B45[:, [1]]
C_PI = np.array([[0.0, 1.0]])


def check_canonical(A, B, C, cf):
    n, p = cf.n, cf.p
    q = n - p
    # eq. 5: the faulty inputs enter only the measured block, and y = x2
    assert np.allclose(cf.B_t[:q], 0.0, atol=1e-10)
    assert np.allclose(cf.C_t, np.hstack([np.zeros((p, q)), np.eye(p)]), atol=1e-10)
    assert np.allclose(cf.A_t, cf.T @ A @ cf.T_inv)
    assert np.allclose(cf.T @ cf.T_inv, np.eye(n))
    assert np.all(np.linalg.eigvals(cf.A11).real < 0)


def check_observer(d):
    cf = d.cf
    n, p = cf.n, cf.p
    q = n - p
    # eq. 12 read back: T G_l = [A12; A22 - A22s], T G_n = [0; I]
    assert np.allclose(cf.T @ d.Gl, np.vstack([cf.A12, cf.A22 - d.A22s]))
    assert np.allclose(cf.T @ d.Gn, np.vstack([np.zeros((q, p)), np.eye(p)]))
    # eq. 9
    assert np.allclose(d.P2 @ d.A22s + d.A22s.T @ d.P2, -d.Q2)
    assert np.all(np.linalg.eigvalsh(d.P2) > 0)
    # eq. 11: in the new coordinates the linear error dynamics are [[A11, 0], [A21, A22s]]
    E = cf.T @ d.error_matrix @ cf.T_inv
    # (zero up to rounding, which grows with the size of the model's entries)
    assert np.allclose(E[:q, q:], 0.0, atol=1e-12 * max(1.0, float(np.abs(d.error_matrix).max())) * n * n)
    assert np.allclose(E[:q, :q], cf.A11)
    assert np.allclose(E[q:, :q], cf.A21)
    assert np.allclose(E[q:, q:], d.A22s)
    ev = np.sort_complex(np.linalg.eigvals(d.error_matrix))
    want = np.sort_complex(np.concatenate([np.linalg.eigvals(cf.A11), np.linalg.eigvals(d.A22s)]))
    assert np.allclose(ev, want)
    assert np.all(ev.real < 0)


def test_paper_observer_reproduces_the_printed_transformation():
    d = design_observer(A45, B_A8, C_PI, [[-1.0]], [[1.0]], rho=4.0, delta=0.0008)
    check_canonical(A45, B_A8, C_PI, d.cf)
    check_observer(d)
    # what the paper prints and ERRATA 2 confirms: T (eq. 47), T B and G_n (eqs. 48-49), A11
    k = 1.925 / 2.331
    assert np.allclose(d.cf.T, [[1.0, -k], [0.0, 1.0]])
    assert d.cf.T[0, 1] == pytest.approx(-0.826, abs=5e-4)
    assert d.cf.B_t[1, 0] == pytest.approx(2.331)
    assert np.allclose(d.Gn.ravel(), [k, 1.0])
    assert d.cf.A11[0, 0] == pytest.approx(-6.852, abs=5e-4)
    assert d.P2[0, 0] == pytest.approx(0.5)
    # ERRATA 8: boundary-layer gain about 5.8e3 1/s
    assert d.boundary_gain == pytest.approx(4 * 2.331 * 0.5 / 0.0008)


def test_printed_gains_follow_a_sign_flipped_A22():
    """ERRATA 2, checked rather than copied: flipping A(2,2) gives the printed A_t and G_l."""
    A_flip = A45.copy()
    A_flip[1, 1] = -A_flip[1, 1]
    cf = canonical_form(A_flip, B_A8, C_PI)
    assert cf.A12[0, 0] == pytest.approx(-11.410, abs=2e-3)
    assert abs(cf.A22[0, 0]) == pytest.approx(6.700, abs=2e-3)
    d = design_observer(A45, B_A8, C_PI)
    assert d.cf.A12[0, 0] != pytest.approx(-11.410, abs=0.1)


def test_general_output_matrix_is_brought_to_zero_identity_form():
    A = np.array([[-3.0, 1.0, 0.0], [0.5, -2.0, 1.0], [0.0, 0.3, -4.0]])
    B = np.array([[1.0], [0.2], [0.5]])
    C = np.array([[1.0, 1.0, 0.0], [0.0, 0.5, 1.0]])
    d = design_observer(A, B, C, A22s=-np.diag([1.0, 2.0]), Q2=np.eye(2))
    check_canonical(A, B, C, d.cf)
    check_observer(d)


@st.composite
def minimum_phase_models(draw):
    """Random (A, B, C) with n = 3, p = 2, m in {1, 2} built in canonical coordinates with a
    stable A11, then hidden by a random well-conditioned change of coordinates."""
    n, p = 3, 2
    m = draw(st.sampled_from([1, 2]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    a11 = -rng.uniform(0.5, 5.0, size=(1, 1))
    A_t = rng.normal(size=(n, n))
    A_t[:1, :1] = a11
    B2 = rng.normal(size=(p, m))
    while np.linalg.svd(B2, compute_uv=False).min() < 0.2:
        B2 = rng.normal(size=(p, m))
    B_t = np.vstack([np.zeros((1, m)), B2])
    C_t = np.hstack([np.zeros((p, 1)), np.eye(p)])
    S = rng.normal(size=(n, n)) + 3 * np.eye(n)
    Si = np.linalg.inv(S)
    return Si @ A_t @ S, Si @ B_t, C_t @ S


@settings(max_examples=25, deadline=None)
@given(minimum_phase_models())
def test_design_properties_hold_for_random_models(model):
    A, B, C = model
    d = design_observer(A, B, C, A22s=-np.eye(C.shape[0]), Q2=np.eye(C.shape[0]))
    check_canonical(A, B, C, d.cf)
    check_observer(d)


@pytest.mark.parametrize(
    "A, B, C, phrase",
    [
        (A45, B45[:, :2], C_PI, "m <= p"),  # two faulty inputs, one output
        (A45, B_A8, np.eye(2), "p < n"),  # every state measured
        (-np.eye(3), [[1.0], [1.0], [0.0]], [[0.0, 1.0, 0.0], [0.0, 2.0, 0.0]], "rank(C)"),
        (A45, [[1.0], [0.0]], C_PI, "rank(CB) = m"),  # A8 would not act on pi_t
        # a stable plant with an invariant zero at +1: C (sI - A)^-1 B = (s - 1) / (s^2 + 2 s + 2)
        ([[1.0, 1.0], [-5.0, -3.0]], [[0.0], [1.0]], C_PI, "A11 stable"),
        (A45, [[1.0], [2.0], [3.0]], C_PI, "wrong number of rows"),
    ],
)
def test_observer_design_refuses_models_that_violate_a_condition(A, B, C, phrase):
    with pytest.raises(DesignError) as ei:
        design_observer(A, B, C)
    assert phrase in str(ei.value)


def test_unstable_zero_is_named():
    with pytest.raises(DesignError, match=r"eigenvalues of A11 \[1\]"):
        canonical_form([[1.0, 1.0], [-5.0, -3.0]], [[0.0], [1.0]], C_PI)


@pytest.mark.parametrize(
    "kw, phrase",
    [
        (dict(A22s=[[1.0]]), "A22s must be stable"),
        (dict(Q2=[[-1.0]]), "Q2: expected positive definite"),
        (dict(rho=0.0), "rho must be positive"),
        (dict(delta=-1.0), "delta must be positive"),
    ],
)
def test_observer_design_refuses_bad_design_matrices(kw, phrase):
    with pytest.raises(DesignError, match=phrase):
        design_observer(A45, B_A8, C_PI, **kw)


def test_lyapunov_p2_solves_eq9_for_matrices():
    A22s = np.array([[-2.0, 1.0], [0.0, -3.0]])
    Q2 = np.array([[2.0, 0.5], [0.5, 1.0]])
    P2 = lyapunov_p2(A22s, Q2)
    assert np.allclose(P2 @ A22s + A22s.T @ P2, -Q2)
    assert np.allclose(P2, P2.T)


def test_smc_design_matrices_and_refusals():
    d = smc_design(A45, B45, -2 * np.eye(2), 5 * np.eye(2))
    assert np.allclose(d.A_s, A45 + 2 * np.eye(2))
    assert np.allclose(d.A_x, -(A45 + 2 * np.eye(2)) @ (-2 * np.eye(2)))
    assert np.allclose(np.sort(d.sliding_eigenvalues.real), [-2, -2])
    assert d.norm_B == pytest.approx(3.476, abs=5e-4)  # ERRATA 6
    with pytest.raises(DesignError, match="S1 must be Hurwitz"):
        smc_design(A45, B45, np.diag([-2.0, 0.5]), 5 * np.eye(2))
    with pytest.raises(DesignError, match="Phi: expected positive definite"):
        smc_design(A45, B45, -2 * np.eye(2), np.diag([5.0, -1.0]))
    with pytest.raises(DesignError, match=r"rank\(B\) = 1"):
        smc_design(A45, [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]], -2 * np.eye(2), 5 * np.eye(2))


@pytest.mark.parametrize("fhat", [[1, 1, 1], [1, 0.5, 1], [0.7, 0.2, 0.9]])
@pytest.mark.parametrize("w", [[1, 1, 1], [2, 0.5, 1]])
def test_allocations_are_right_inverses_and_minimise_their_costs(fhat, w):
    F = np.diag(fhat)
    W = np.diag(w)
    rng = np.random.default_rng(1)
    N = sla.null_space(B45 @ F)  # directions that leave B F u unchanged
    for name in ("eq34", "min_effort"):
        M = allocation_matrix(name, B45, fhat, w)
        assert np.allclose(B45 @ F @ M, np.eye(2))
    v = rng.normal(size=2)
    u34 = allocation_matrix("eq34", B45, fhat, w) @ v
    ume = allocation_matrix("min_effort", B45, fhat, w) @ v
    for _ in range(20):
        du = N @ rng.normal(size=N.shape[1])
        # ERRATA 5: eq. 34-35 minimise (F u)^T W^-1 (F u); min_effort minimises u^T W u
        cost34 = lambda u: (F @ u) @ np.linalg.inv(W) @ (F @ u)  # noqa: E731
        assert cost34(u34) <= cost34(u34 + du) + 1e-12
        assert ume @ W @ ume <= (ume + du) @ W @ (ume + du) + 1e-12


def test_allocations_differ_for_a_partial_fault_and_agree_without_one():
    a = allocation_matrix("eq34", B45, [1, 0.5, 1], [1, 1, 1])
    b = allocation_matrix("min_effort", B45, [1, 0.5, 1], [1, 1, 1])
    assert not np.allclose(a, b)
    assert np.allclose(allocation_matrix("eq34", B45, [1, 1, 1], [1, 1, 1]),
                       allocation_matrix("min_effort", B45, [1, 1, 1], [1, 1, 1]))
    assert np.allclose(allocation_matrix("eq34", B45, [1, 1, 1], [1, 1, 1]), np.linalg.pinv(B45))
    assert np.allclose(b_star(B45, [1, 1, 1]), np.linalg.pinv(B45))


def test_allocation_refusals():
    with pytest.raises(DesignError, match="eq34: F-hat\\^-1 needs every entry > 0"):
        allocation_matrix("eq34", B45, [1, 0, 1], [1, 1, 1])
    allocation_matrix("min_effort", B45, [1, 0, 1], [1, 1, 1])  # the rest still span
    with pytest.raises(DesignError, match="too few working actuators"):
        allocation_matrix("min_effort", B45, [0, 0, 1], [1, 1, 1])
    with pytest.raises(DesignError, match="W must be positive definite"):
        allocation_matrix("min_effort", B45, [1, 1, 1], [1, -1, 1])


def test_eq27_bound_matches_errata_6():
    M = allocation_matrix("eq34", B45, [1, 0.5, 1], [1, 1, 1])
    rep = eq27(B45, M, 0.25, f_true=[1, 0, 1], fhat=[1, 0.5, 1])
    assert rep.norm_fhat_inv_bstar == pytest.approx(0.8995, abs=5e-5)
    assert rep.bound == pytest.approx(1 / (rep.norm_B * rep.norm_fhat_inv_bstar))
    assert rep.bound == pytest.approx(0.32, abs=1e-3)
    assert rep.eta0_inside and rep.ftilde_norm == pytest.approx(0.5) and not rep.inside
    assert "OUTSIDE" in rep.describe()


def test_lqr_solves_the_riccati_equation_of_the_augmented_model():
    K = lqr_design(A45, [100, 100, 1, 1], [1, 1])
    n = 2
    Az = np.block([[np.zeros((n, n)), -np.eye(n)], [np.zeros((n, n)), A45]])
    Bz = np.vstack([np.zeros((n, n)), np.eye(n)])
    Q = np.diag([100.0, 100, 1, 1])
    Acl = Az - Bz @ K
    assert np.all(np.linalg.eigvals(Acl).real < 0)
    # the cost matrix of this K (a Lyapunov equation, not the Riccati solver) ...
    P = sla.solve_continuous_lyapunov(Acl.T, -(Q + K.T @ K))
    # ... satisfies the optimality conditions: K = R^-1 Bz^T P and eq. A9
    assert np.allclose(K, Bz.T @ P, atol=1e-8)
    assert np.allclose(Az.T @ P + P @ Az - P @ Bz @ Bz.T @ P + Q, 0, atol=1e-7)
    with pytest.raises(DesignError, match="integral states need positive weights"):
        lqr_design(A45, [0, 1, 1, 1], [1, 1])
