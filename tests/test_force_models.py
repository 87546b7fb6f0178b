"""f_grind estimators: accuracy, anchors, range, JSON codec, selection, real-time tables."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from sklearn.base import clone

from lfd_deburr.errors import InputError, OutOfRangeError
from lfd_deburr.force_models import (
    FORCE_MODELS,
    BayesForceModel,
    ForceTable,
    RBFForceModel,
    model_from_dict,
    model_to_dict,
    select_force_model,
)

K_Z = 290.0  # N/mm: a linear cell (the former simulator default)


def deflection_pairs(n=300, seed=0, two_inputs=False, lo=5.0, hi=30.0):
    """Noisy pairs of a slightly nonlinear deflection law: δ = Fn/K + 2e-5 Fn² (mm)."""
    rng = np.random.default_rng(seed)
    fn = rng.uniform(lo, hi, n)
    ft = 0.35 * fn + rng.normal(0, 0.2, n)
    delta = fn / K_Z + 2e-5 * fn**2 + rng.normal(0, 0.002, n)
    X = np.c_[fn, ft] if two_inputs else fn[:, None]
    return X, delta


def truth(fn):
    return fn / K_Z + 2e-5 * fn**2


@pytest.fixture(
    scope="module",
    params=[(k, two) for k in FORCE_MODELS for two in (False, True)],
    ids=lambda p: f"{p[0]}-{'fn_ft' if p[1] else 'fn'}",
)
def fitted(request):
    kind, two = request.param
    X, y = deflection_pairs(two_inputs=two)
    return FORCE_MODELS[kind]().fit(X, y), two


def query(fn, two):
    fn = np.atleast_1d(np.asarray(fn, float))
    return np.c_[fn, 0.35 * fn] if two else fn[:, None]


def test_learns_the_deflection_law_within_5_percent(fitted):
    model, two = fitted
    fn = np.linspace(7.0, 28.0, 30)
    pred = model.predict(query(fn, two))
    np.testing.assert_allclose(pred, truth(fn), rtol=0.05)


@given(fn=st.floats(-1e6, 1e6))
def test_zero_force_anchor_holds_exactly(fn):
    # Fitted once per example would be slow: one shared model per estimator kind.
    for model in _ANCHOR_MODELS:
        f = model.predict([[fn]])[0]
        if fn <= 0.0:
            assert f == 0.0
        assert np.isfinite(f)
    for model in _ANCHOR_MODELS:
        assert model.predict([[0.0]])[0] == 0.0


_ANCHOR_MODELS = [cls().fit(*deflection_pairs(n=120)) for cls in FORCE_MODELS.values()]


def test_no_pull_to_zero_at_the_force_limit():
    # The fit has no f(L) = 0 pseudo samples: between the data (≤ 30 N) and L the curve
    # is not bent down, so the model's correction at 35 N is not below the one at 30 N.
    model = RBFForceModel().fit(*deflection_pairs())
    f30, f35, f39 = model.predict(np.array([[30.0], [35.0], [39.0]]))
    assert f35 > 0.8 * f30 and f39 > 0.6 * f30
    table = ForceTable(model)
    assert table(35.0) == pytest.approx(table(30.0)) == pytest.approx(table(39.9))


def test_json_round_trip_is_exact(fitted):
    model, two = fitted
    text = json.dumps(model_to_dict(model))
    decoded = model_from_dict(json.loads(text))
    assert type(decoded) is type(model)
    assert decoded.get_params() == model.get_params()
    fn = np.linspace(-5.0, 45.0, 501)
    np.testing.assert_array_equal(decoded.predict(query(fn, two)), model.predict(query(fn, two)))
    assert decoded.fn_range_ == model.fn_range_
    # And once more through JSON: stable.
    assert json.dumps(model_to_dict(decoded)) == text


def test_extrapolation_is_flagged_and_strict_mode_raises(fitted):
    model, two = fitted
    lo, hi = model.fn_range_
    X = query([0.0, (lo + hi) / 2, hi + 1.0], two)
    np.testing.assert_array_equal(model.extrapolating(X), [False, False, True])
    with pytest.raises(OutOfRangeError, match=r"X\[2, 0\].*outside the training range"):
        model.predict(X, strict=True)
    model.predict(X[:2], strict=True)  # inside: fine


def test_bayes_gives_a_predictive_std_that_grows_away_from_the_data():
    rng = np.random.default_rng(1)
    fn = np.r_[rng.uniform(2, 10, 100), rng.uniform(30, 35, 100)]
    model = BayesForceModel().fit(fn[:, None], truth(fn) + rng.normal(0, 0.002, fn.size))
    _, std = model.predict(np.array([[5.0], [20.0], [32.0]]), return_std=True)
    assert std[1] > std[0] and std[1] > std[2]
    assert std[0] == pytest.approx(0.002, rel=0.5)  # the noise level it estimated
    with pytest.raises(InputError, match="return_std"):
        RBFForceModel().fit(*deflection_pairs()).predict([[10.0]], return_std=True)


def test_scikit_learn_estimator_api():
    model = RBFForceModel(n_basis=6, width=1.0, alpha=0.01)
    assert model.get_params()["n_basis"] == 6
    twin = clone(model).set_params(n_basis=9)
    assert twin.n_basis == 9 and model.n_basis == 6
    assert not hasattr(model, "coef_")  # the constructor stores parameters only
    X, y = deflection_pairs()
    assert model.fit(X, y).score(X, y) > 0.9


@pytest.mark.parametrize(
    "X, y, field",
    [
        ([[1.0], [np.nan], [3.0]], [0, 0, 0], r"X\[1, 0\]"),
        ([[1.0], [2.0], [3.0]], [0, np.inf, 0], r"y\[1\]"),
        ([[1.0], [2.0], [3.0]], [0, 0], "y: has 2 values"),
        ([[1.0, 2.0, 3.0]] * 3, [0, 0, 0], r"X: must have shape"),
        ([[1.0], [2.0]], [0, 0], "at least 3"),
        ([[10.0], [20.0], [45.0]], [0, 0, 0], "force limit"),
    ],
)
def test_bad_training_input_names_the_field(X, y, field):
    with pytest.raises(InputError, match=field):
        RBFForceModel().fit(X, y)


def test_predict_checks_its_input():
    model = RBFForceModel().fit(*deflection_pairs())
    with pytest.raises(InputError, match=r"X\[0, 0\]"):
        model.predict([[float("nan")]])
    with pytest.raises(InputError, match="fitted on 1"):
        model.predict([[1.0, 2.0]])


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(format="other"), "model.format"),
        (lambda d: d.update(kind="gpr"), "model.kind"),
        (lambda d: d["params"].update(evil="__import__('os')"), "model.params"),
        (lambda d: d.pop("state"), "model.state"),
        (lambda d: d["state"].pop("coef"), "model.state"),
    ],
)
def test_decoding_rejects_malformed_json(mutate, field):
    data = model_to_dict(RBFForceModel().fit(*deflection_pairs()))
    mutate(data)
    with pytest.raises(InputError, match=field):
        model_from_dict(data)


def test_grouped_selection_scores_on_unseen_runs():
    parts = [deflection_pairs(n=100, seed=s) for s in range(3)]
    X = np.vstack([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    groups = np.repeat(["run-a", "run-b", "run-c"], 100)
    choice = select_force_model(X, y, groups=groups, estimator="auto")
    assert set(choice.cv_rmse) == set(FORCE_MODELS)
    assert choice.grouped and choice.n_splits == 3
    assert choice.kind == min(choice.cv_rmse, key=choice.cv_rmse.get)
    # The CV error is close to the noise level (0.002 mm): a good model was chosen.
    assert choice.cv_rmse[choice.kind] < 0.003
    fn = np.linspace(7, 28, 20)
    np.testing.assert_allclose(choice.model.predict(fn[:, None]), truth(fn), rtol=0.05)
    with pytest.raises(InputError, match="groups"):
        select_force_model(X, y, groups=np.zeros(len(y)))
    with pytest.raises(InputError, match="estimator"):
        select_force_model(X, y, estimator="svm")


def test_force_table_matches_the_model(fitted):
    model, two = fitted
    table = ForceTable(model)
    # mm: far below the scanner's resolution (4097 nodes for Fn; 257 × 257 for Fn, Ft)
    assert table.max_error() < (1e-4 if two else 1e-6)
    assert table(0.0) == 0.0 and table(model.force_limit) == 0.0 and table(-3.0) == 0.0
    assert table(1e9) == 0.0
