"""The DLIRL network: input transform, cumulants, policy probabilities and actions."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from dlirl.errors import SchemaError
from dlirl.features.schema import FeatureSchema
from dlirl.models.cumulants import CUMULANT_NAMES, state_cumulants
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.models.policies import DlirlPolicy
from dlirl.models.policy import Observation, Policy
from dlirl.models.transform import InputTransform

SCHEMA = FeatureSchema.make()


def random_states(n: int, seed: int = 0, schema: FeatureSchema = SCHEMA) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 1, (n, schema.window, schema.n_features)).astype(np.float32)
    s[..., schema.index("vx")] += 25
    for c in schema.columns:
        if c.startswith("ttc_"):
            s[..., schema.index(c)] = rng.choice([-1.0, 0.0, 3.0, 100.0], (n, schema.window))
    return s


def obs(states: np.ndarray) -> Observation:
    b = states.shape[0]
    return Observation(states, np.full((b, 8), np.nan, np.float32), np.full((b, 8), np.nan, np.float32))


@pytest.fixture
def model() -> DlirlModel:
    torch.manual_seed(0)
    return DlirlModel(SCHEMA).eval()


def test_transform_standardises_plain_columns_and_bounds_ttc() -> None:
    schema = FeatureSchema.make(lane_state=False)
    mean = np.array([20.0, 0.0, 0.0, 0.0], np.float32)
    std = np.array([5.0, 1.0, 2.0, 1.0], np.float32)
    tr = InputTransform(schema, mean, std)
    row = np.array([30.0, 0.5, 1.0, 0.0, 4.0, -1.0, 0.0, 100.0, -1, -1, -1, -1], np.float32)
    out = tr(torch.from_numpy(row)[None, None, :])[0, 0].numpy()
    # plain: (30-20)/5 = 2, 0.5, 1/2, 0; then 8 presence flags, then 8 values of 1/(1+ttc)
    np.testing.assert_allclose(out[:4], [2.0, 0.5, 0.5, 0.0])
    np.testing.assert_allclose(out[4:12], [1, 0, 1, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(out[12:], [0.2, 0.0, 1.0, 1 / 101, 0, 0, 0, 0], rtol=1e-6)


def test_state_cumulants_by_hand() -> None:
    s = np.full((1, 4, SCHEMA.n_features), -1.0, np.float32)
    n = s.copy()
    ix = SCHEMA.index
    s[0, -1, ix("ax_prev")], s[0, -1, ix("ay_prev")] = 1.0, 0.0
    n[0, -1, ix("vx")], n[0, -1, ix("vy")] = 20.0, -0.5
    n[0, -1, ix("ax_prev")], n[0, -1, ix("ay_prev")] = 2.0, 0.2  # jerk (2-1)/0.2 = 5, 0.2/0.2 = 1
    n[0, -1, ix("ttc_front")] = 4.0  # 1/(1+4) = 0.2
    n[0, -1, ix("ttc_left_front")], n[0, -1, ix("ttc_left_back")] = 9.0, 1.0  # left: 1/(1+1)
    n[0, -1, ix("lane_offset")] = 0.3
    phi = dict(zip(CUMULANT_NAMES, state_cumulants(s, n, SCHEMA)[0], strict=True))
    expect = {"vx": 20, "vx2": 400, "ax2": 4, "ay2": 0.04, "jerk_x2": 25, "jerk_y2": 1,
              "risk_front": 0.2, "risk_back": 0, "risk_left": 0.5, "risk_right": 0,
              "lane_offset2": 0.09, "abs_vy": 0.5}
    for k, v in expect.items():
        assert phi[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k


def test_psi_covers_every_action_of_the_grid(model: DlirlModel) -> None:
    psi_lon, psi_lat = model.psi_grids(torch.from_numpy(random_states(5)))
    assert psi_lon.shape == (5, 41, 12) and psi_lat.shape == (5, 31, 12)


def test_pi_sums_to_one(model: DlirlModel) -> None:
    pol = DlirlPolicy(model)
    p_lon, p_lat = pol.probs(obs(random_states(64)))
    np.testing.assert_allclose(p_lon.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(p_lat.sum(axis=1), 1.0, rtol=1e-5)
    assert (p_lon > 0).all() and (p_lat > 0).all()


def _peaked(model: DlirlModel, monkeypatch: pytest.MonkeyPatch, j_lon: int, j_lat: int) -> None:
    """Make Q 120 at one bin per axis and 0 elsewhere."""
    def q(j: int):  # type: ignore[no-untyped-def]
        def f(hidden: torch.Tensor, group: object) -> torch.Tensor:
            out = torch.zeros(hidden.shape[:2])
            out[:, j] = 120.0
            return out
        return f
    monkeypatch.setattr(model.lon, "q_grid", q(j_lon))
    monkeypatch.setattr(model.lat, "q_grid", q(j_lat))


def test_expected_action_of_a_peaked_q_is_that_bins_value(model: DlirlModel,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    _peaked(model, monkeypatch, 30, 5)  # lon grid step 0.2 from -5: bin 30 = 1.0; lat bin 5 = -1.0
    pol = DlirlPolicy(model)
    a = pol.act(obs(random_states(3)))
    np.testing.assert_allclose(a, [[1.0, -1.0]] * 3, atol=1e-5)
    sampled = pol.act(obs(random_states(3)), stochastic=True, rng=np.random.default_rng(0))
    np.testing.assert_allclose(sampled, [[1.0, -1.0]] * 3, atol=1e-5)


def test_stochastic_acting_is_seeded_and_spreads(model: DlirlModel) -> None:
    pol = DlirlPolicy(model)
    o = obs(random_states(2000, seed=3))
    a1 = pol.act(o, stochastic=True, rng=np.random.default_rng(7))
    a2 = pol.act(o, stochastic=True, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a1, a2)
    assert a1.dtype == np.float32 and a1.shape == (2000, 2)
    assert np.isin(a1[:, 0], model.lon.grid.numpy()).all()
    # an untrained network's π is broad: samples spread over many bins, the mean is near E_π[a]
    assert len(np.unique(a1[:, 0])) > 10
    assert abs(a1[:, 0].mean() - pol.act(o)[:, 0].mean()) < 0.1


def test_policy_protocol_and_wrong_schema(model: DlirlModel) -> None:
    pol = DlirlPolicy(model)
    assert isinstance(pol, Policy)
    with pytest.raises(SchemaError, match=r"\[B, 4, 15\]"):
        pol.act(obs(random_states(2, schema=FeatureSchema.make(lane_state=False))))


def test_two_hot_label_weights_the_two_neighbouring_bins(model: DlirlModel) -> None:
    lab = model.lon.two_hot(torch.tensor([-4.9, 3.5, -5.0]))
    assert lab[0, 0] == pytest.approx(0.5) and lab[0, 1] == pytest.approx(0.5)
    assert lab[1, -1] == pytest.approx(1.0)  # beyond the grid: the last bin
    assert lab[2, 0] == pytest.approx(1.0)
    np.testing.assert_allclose(lab.sum(dim=1).numpy(), 1.0)
    assert float(lab[0] @ model.lon.grid) == pytest.approx(-4.9, abs=1e-6)


def test_gpi_takes_the_best_group(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    m = DlirlModel(SCHEMA, DlirlConfig(n_groups=2)).eval()
    psi = torch.zeros(1, 41, 12)
    psi[0, 3, 0] = 1.0  # group 0 prefers bin 3 (w0 = e0), group 1 bin 7 (w1 = 2 e1)
    psi[0, 7, 1] = 1.0
    with torch.no_grad():
        m.lon.w.zero_()
        m.lon.w[0, 0] = 1.0
        m.lon.w[1, 1] = 2.0
    with torch.no_grad():
        q = m.lon.q_values(psi, None)[0]
        assert float(q[7]) == pytest.approx(2.0) and float(q[3]) == pytest.approx(1.0)
        assert int(q.argmax()) == 7
        assert int(m.lon.q_values(psi, 0)[0].argmax()) == 3


def test_counterfactual_cumulants_at_the_recorded_action_are_the_observed_ones() -> None:
    from dlirl.models.cumulants import counterfactual_cumulants

    rng = np.random.default_rng(0)
    s = random_states(6, seed=1)
    ix = SCHEMA.index
    acts = np.stack([rng.uniform(-2, 2, 6), rng.uniform(-1, 1, 6)], axis=1).astype(np.float32)
    n = np.roll(s, -1, axis=1).copy()
    n[:, -1] = s[:, -1]
    # the next frame as the kinematics of the features make it: v' = v + a dt, a_prev' = a
    n[:, -1, ix("vx")] = s[:, -1, ix("vx")] + acts[:, 0] * 0.2
    n[:, -1, ix("vy")] = s[:, -1, ix("vy")] + acts[:, 1] * 0.2
    n[:, -1, ix("ax_prev")], n[:, -1, ix("ay_prev")] = acts[:, 0], acts[:, 1]
    phi = torch.from_numpy(state_cumulants(s, n, SCHEMA))
    for k, axis in enumerate(("lon", "lat")):
        grid = torch.from_numpy(acts[:, k].copy())  # a "grid" holding each sample's own action
        cf = counterfactual_cumulants(phi, torch.from_numpy(s[:, -1]), torch.from_numpy(n[:, -1]),
                                      torch.from_numpy(acts), grid, axis, SCHEMA)
        diag = cf[torch.arange(6), torch.arange(6)]
        np.testing.assert_allclose(diag.numpy(), phi.numpy(), rtol=1e-4, atol=1e-3)


def test_folded_q_equals_psi_dot_w() -> None:
    torch.manual_seed(1)
    m = DlirlModel(SCHEMA, DlirlConfig(n_groups=3)).eval()
    with torch.no_grad():
        m.lon.w.normal_()
        hidden = m.lon.hidden(m.lon.encoder(m.transform(torch.from_numpy(random_states(7)))))
        psi = m.lon.psi_head(hidden)
        groups = torch.tensor([0, 1, 2, 2, 1, 0, 1])
        for g in (1, None, groups):
            np.testing.assert_allclose(m.lon.q_grid(hidden, g).numpy(),
                                       m.lon.q_values(psi, g).numpy(), rtol=1e-4, atol=1e-5)


def _grads(m: DlirlModel) -> dict[str, torch.Tensor]:
    out = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    m.zero_grad(set_to_none=True)
    return out


@pytest.mark.parametrize("cumulants", ["learned", "state"])
def test_axes_side_by_side_give_the_serial_numbers_on_the_threads_given(cumulants: str) -> None:
    """On 2 torch threads the two axis networks run side by side, one thread each: the loss,
    its parts and every gradient of dlirl_backward (and of dlirl_loss) are bit for bit those
    of the plain loss backpropagated on one thread; the lateral network ran in the axis
    thread on 1 intra-op thread, and the caller's thread count is back after the block."""
    from dlirl.models.dlirl import axes_side_by_side, run_axes
    from dlirl.testing.train import idm_samples
    from dlirl.torchdevice import single_thread
    from dlirl.train.dlirl import dlirl_backward, dlirl_loss, make_batch

    s = idm_samples(25.0, 4, 16, seed=0)
    torch.manual_seed(0)
    m = DlirlModel(s.schema, DlirlConfig(cumulants=cumulants)).train()
    b = make_batch(m, s)
    with single_thread():
        loss, parts = dlirl_loss(m, b)
        loss.backward()
    serial = _grads(m)
    assert set(parts) == {f"{a}_{t}" for a in ("lon", "lat") for t in ("ce", "mse", "itd")} | {"loss"}
    assert len(serial) > 10
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with axes_side_by_side():
            where = run_axes(lambda col: (threading.current_thread().name,
                                          torch.get_num_threads()))
            side_parts = dlirl_backward(m, b)
            side = _grads(m)
            loss2, parts2 = dlirl_loss(m, b)
            loss2.backward()
            forward_side = _grads(m)
            with torch.no_grad():  # the caller's grad mode reaches the axis thread
                assert not dlirl_loss(m, b)[0].requires_grad
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert where[0] == (threading.current_thread().name, 1)
    assert where[1][0].startswith("dlirl-axis") and where[1][1] == 1
    assert side_parts == parts and parts2 == parts and torch.equal(loss2, loss)
    for grads in (side, forward_side):
        assert grads.keys() == serial.keys()
        for n, g in grads.items():
            assert torch.equal(g, serial[n]), n


def test_axes_side_by_side_change_nothing_on_one_thread() -> None:
    """An experiment worker's single torch thread: the axes run one after the other on it."""
    from dlirl.models.dlirl import axes_side_by_side, run_axes
    from dlirl.torchdevice import single_thread

    with single_thread(), axes_side_by_side():
        where = run_axes(lambda col: (threading.current_thread().name, torch.get_num_threads()))
    assert where == ((threading.current_thread().name, 1),) * 2


def test_policy_acts_the_same_on_two_threads_and_restores_the_count(model: DlirlModel) -> None:
    from dlirl.torchdevice import single_thread

    o = obs(random_states(64, seed=3))
    with single_thread():
        one = model.policy().probs(o)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        two = model.policy().probs(o)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    for a, c in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, c)
